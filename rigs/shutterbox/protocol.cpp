// unlight shutter box — protocol version 1 core (see protocol.h, docs/shutterbox.md).
#include "protocol.h"

namespace sb {

namespace {
bool is_space(char c) { return c == ' '; }
char upper(char c) { return (c >= 'a' && c <= 'z') ? char(c - 32) : c; }
bool word_is(const char* w, const char* name) {  // case-insensitive command word
  while (*w && *name) {
    if (upper(*w) != *name) return false;
    ++w;
    ++name;
  }
  return *w == 0 && *name == 0;
}
}  // namespace

bool parse_u32(const char* s, uint32_t* out) {
  uint32_t v = 0;
  uint8_t base = 10;
  if (s[0] == '0' && (s[1] == 'x' || s[1] == 'X')) {
    base = 16;
    s += 2;
  }
  if (!*s) return false;
  for (; *s; ++s) {
    uint8_t d;
    char c = *s;
    if (c >= '0' && c <= '9') d = uint8_t(c - '0');
    else if (base == 16 && c >= 'a' && c <= 'f') d = uint8_t(c - 'a' + 10);
    else if (base == 16 && c >= 'A' && c <= 'F') d = uint8_t(c - 'A' + 10);
    else return false;
    // overflow check before v = v * base + d
    if (v > (0xFFFFFFFFu - d) / base) return false;
    v = v * base + d;
  }
  *out = v;
  return true;
}

Box::Box(const Hal& hal, uint8_t channels)
    : hal_(hal), channels_(channels > MAX_CHANNELS ? MAX_CHANNELS : channels), len_(0),
      overlong_(false), bad_(false), active_(0), fires_(0), out_len_(0) {
  for (uint8_t i = 0; i < MAX_CHANNELS; ++i) start_us_[i] = hold_us_[i] = 0;
}

void Box::banner() {
  reply_begin("# unlight-shutterbox 1 ready");
  reply_end();
}

void Box::feed(uint8_t b) {
  if (b == '\n') {
    if (overlong_) {
      error(2, "line too long");
    } else if (bad_) {
      error(1, "bad byte");
    } else {
      line_[len_] = 0;
      command();
    }
    len_ = 0;
    overlong_ = bad_ = false;
    return;
  }
  if (b == '\r' || overlong_) return;
  if (len_ >= MAX_LINE) {  // stop storing; discard to the LF, then answer once
    overlong_ = true;
    return;
  }
  if (b < 0x20 || b > 0x7E) bad_ = true;
  line_[len_++] = char(b);
}

void Box::poll() {
  if (!active_) return;
  uint32_t now = hal_.now_us();
  uint8_t due = 0;
  for (uint8_t ch = 0; ch < channels_; ++ch) {
    // modular elapsed time: correct across the 2^32 wrap
    if ((active_ >> ch & 1) && uint32_t(now - start_us_[ch]) >= hold_us_[ch]) due |= uint8_t(1u << ch);
  }
  if (due) {
    hal_.open(due);
    active_ &= uint8_t(~due);
  }
}

void Box::command() {
  char* argv[4];
  uint8_t argc = 0;
  char* p = line_;
  while (*p) {
    while (is_space(*p)) *p++ = 0;
    if (!*p) break;
    if (argc == 4) {
      error(3, "too many arguments");
      return;
    }
    argv[argc++] = p;
    while (*p && !is_space(*p)) ++p;
  }
  if (argc == 0) return;  // empty line: no reply (resynchronisation)
  poll();
  const char* w = argv[0];
  if (word_is(w, "HELLO")) {
    if (argc != 1) return error(3, "HELLO takes no arguments");
    reply_begin("OK HELLO unlight-shutterbox ");
    put_u32(PROTOCOL_VERSION);
    put(" channels=");
    put_u32(channels_);
    put(" clock=us fw=" SB_FIRMWARE);
    reply_end();
  } else if (word_is(w, "STATUS")) {
    if (argc != 1) return error(3, "STATUS takes no arguments");
    reply_begin("OK STATUS t=");
    put_u32(hal_.now_us());
    put(" active=");
    put_u32(active_);
    put(" fires=");
    put_u32(fires_);
    reply_end();
  } else if (word_is(w, "RELEASE")) {
    if (argc != 1) return error(3, "RELEASE takes no arguments");
    if (active_) hal_.open(active_);
    active_ = 0;
    reply_begin("OK RELEASE t=");
    put_u32(hal_.now_us());
    reply_end();
  } else if (word_is(w, "FIRE")) {
    cmd_fire(false, argv, argc);
  } else if (word_is(w, "BULB")) {
    cmd_fire(true, argv, argc);
  } else {
    error(1, "unknown command");
  }
}

void Box::cmd_fire(bool bulb, char** argv, uint8_t argc) {
  if (argc != 3) return error(3, bulb ? "BULB takes <mask> <duration_ms>" : "FIRE takes <mask> <hold_ms>");
  uint32_t mask, ms;
  if (!parse_u32(argv[1], &mask) || !parse_u32(argv[2], &ms)) return error(3, "not a number");
  uint32_t hi = bulb ? 3600000u : 10000u;
  if (ms < 1 || ms > hi) return error(3, bulb ? "duration_ms 1..3600000" : "hold_ms 1..10000");
  if (mask == 0 || (mask >> channels_) != 0) return error(4, "bad mask");
  if (mask & active_) {
    for (uint8_t ch = 0; ch < channels_; ++ch) {
      if ((mask & active_) >> ch & 1) {
        reply_begin("ERR 5 busy ch");
        put_u32(ch);
        reply_end();
        return;
      }
    }
  }
  uint8_t m = uint8_t(mask);
  uint32_t t = hal_.close(m);  // every channel in one port write: one timestamp
  for (uint8_t ch = 0; ch < channels_; ++ch) {
    if (m >> ch & 1) {
      start_us_[ch] = t;
      hold_us_[ch] = ms * 1000u;
    }
  }
  active_ |= m;
  ++fires_;
  reply_begin(bulb ? "OK BULB " : "OK FIRE ");
  put_u32(mask);
  put(" ");
  put_u32(ms);
  for (uint8_t ch = 0; ch < channels_; ++ch) {
    if (m >> ch & 1) {
      put(" ch");
      put_u32(ch);
      put("=");
      put_u32(t);
    }
  }
  reply_end();
}

void Box::reply_begin(const char* s) {
  out_len_ = 0;
  put(s);
}

void Box::put(const char* s) {
  while (*s && out_len_ < sizeof(out_) - 2) out_[out_len_++] = *s++;
}

void Box::put_u32(uint32_t v) {
  char tmp[11];
  uint8_t n = 0;
  do {
    tmp[n++] = char('0' + v % 10);
    v /= 10;
  } while (v);
  while (n && out_len_ < sizeof(out_) - 2) out_[out_len_++] = tmp[--n];
}

void Box::reply_end() {
  out_[out_len_++] = '\r';
  out_[out_len_++] = '\n';
  hal_.write(out_, out_len_);
  out_len_ = 0;
}

void Box::error(uint8_t code, const char* msg) {
  reply_begin("ERR ");
  put_u32(code);
  put(" ");
  put(msg);
  reply_end();
}

}  // namespace sb
