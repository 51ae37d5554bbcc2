// The shutter-box protocol core on a POSIX host: reads commands on stdin, replies on
// stdout, logs contact closures to stderr. The tests run it with stdin/stdout on a pty's
// master side and drive it with capture/shutterbox.py through the slave, so the firmware's
// parser and formatter are checked against the same client the field uses.
#include <errno.h>
#include <poll.h>
#include <stdio.h>
#include <stdlib.h>
#include <time.h>
#include <unistd.h>

#include "protocol.h"

namespace {
uint8_t g_closed = 0;

uint32_t hal_now_us() {
  timespec ts;
  clock_gettime(CLOCK_MONOTONIC, &ts);
  uint64_t us = uint64_t(ts.tv_sec) * 1000000u + uint64_t(ts.tv_nsec) / 1000u;
  return uint32_t(us);
}

uint32_t hal_close(uint8_t mask) {
  uint32_t t = hal_now_us();
  g_closed |= mask;
  fprintf(stderr, "close %u at %u\n", unsigned(mask), unsigned(t));
  return t;
}

void hal_open(uint8_t mask) {
  g_closed &= uint8_t(~mask);
  fprintf(stderr, "open %u at %u\n", unsigned(mask), unsigned(hal_now_us()));
}

void hal_write(const char* data, uint8_t n) {
  while (n) {
    ssize_t w = write(1, data, n);
    if (w < 0) {
      if (errno == EINTR || errno == EAGAIN) continue;
      exit(0);
    }
    data += w;
    n = uint8_t(n - w);
  }
}

const sb::Hal HAL = {hal_now_us, hal_close, hal_open, hal_write};
}  // namespace

int main(int argc, char** argv) {
  int channels = argc > 1 ? atoi(argv[1]) : 4;
  pid_t parent = getppid();
  sb::Box box(HAL, uint8_t(channels));
  box.banner();
  for (;;) {
    pollfd p = {0, POLLIN, 0};
    int r = poll(&p, 1, 1);
    if (getppid() != parent) return 0;  // our test harness went away: do not linger
    if (r > 0 && (p.revents & POLLIN)) {
      unsigned char buf[256];
      ssize_t n = read(0, buf, sizeof buf);
      if (n == 0) return 0;
      if (n < 0) {
        if (errno == EINTR || errno == EAGAIN || errno == EIO) {
          usleep(2000);  // EIO: no one has the pty's other side open right now
          continue;
        }
        return 0;
      }
      for (ssize_t i = 0; i < n; ++i) box.feed(buf[i]);
    } else if (r > 0 && (p.revents & (POLLHUP | POLLERR))) {
      usleep(2000);
    }
    box.poll();
  }
}
