// unlight shutter box — protocol version 1 (docs/shutterbox.md), the board-independent core.
//
// The core parses command lines byte by byte and formats replies; everything that touches
// hardware goes through a Hal of plain function pointers, so the same file builds for the
// ATmega328P (avr_main.cpp, avr-g++ + avr-libc, no Arduino core) and for a POSIX host
// (host_main.cpp), where the project's tests run the real client against it on a pty.
// No heap, no STL, no printf: it fits a 2 KiB-RAM part.
#ifndef UNLIGHT_SHUTTERBOX_PROTOCOL_H
#define UNLIGHT_SHUTTERBOX_PROTOCOL_H

#include <stdint.h>

namespace sb {

const uint8_t PROTOCOL_VERSION = 1;
const uint8_t MAX_LINE = 64;     // bytes before the LF
const uint8_t MAX_CHANNELS = 8;
#define SB_FIRMWARE "1.0.0"

struct Hal {
  // the free-running microsecond clock (wraps at 2^32)
  uint32_t (*now_us)();
  // close the contacts of every channel in `mask` at one instant; returns the box time
  // at which they closed (read in the same critical section as the port write)
  uint32_t (*close)(uint8_t mask);
  // open the contacts of every channel in `mask`
  void (*open)(uint8_t mask);
  // send bytes to the host (may block until sent)
  void (*write)(const char* data, uint8_t n);
};

class Box {
 public:
  Box(const Hal& hal, uint8_t channels);
  void banner();            // "# unlight-shutterbox 1 ready"
  void feed(uint8_t byte);  // one received byte
  void poll();              // call often: releases channels whose hold has passed
  uint8_t active() const { return active_; }

 private:
  void command();
  void cmd_fire(bool bulb, char** argv, uint8_t argc);
  void reply_begin(const char* s);
  void put(const char* s);
  void put_u32(uint32_t v);
  void reply_end();
  void error(uint8_t code, const char* msg);

  const Hal& hal_;
  uint8_t channels_;
  char line_[MAX_LINE + 1];
  uint8_t len_;
  bool overlong_;
  bool bad_;
  uint8_t active_;
  uint32_t start_us_[MAX_CHANNELS];
  uint32_t hold_us_[MAX_CHANNELS];
  uint32_t fires_;
  char out_[112];
  uint8_t out_len_;
};

// "123" or "0x7b" → value; false when not a number or above 2^32-1
bool parse_u32(const char* s, uint32_t* out);

}  // namespace sb

#endif
