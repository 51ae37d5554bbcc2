// unlight shutter box firmware for the ATmega328P (Arduino Uno / Nano / Pro Mini 5 V,
// 16 MHz), written against avr-libc directly (no Arduino core): USART0 at 115200 baud,
// Timer1 as a 2 MHz free-running clock for the microsecond timestamps, channels 0-3 on
// PD4-PD7 (Arduino pins D4-D7) driving one PC817 opto-coupler each (README.md: wiring),
// the on-board LED (PB5, D13) lit while any channel is closed.
#include <avr/interrupt.h>
#include <avr/io.h>
#include <util/atomic.h>

#include "protocol.h"

#ifndef F_CPU
#define F_CPU 16000000UL
#endif
#ifndef SB_BAUD
#define SB_BAUD 115200UL
#endif
#ifndef SB_CHANNELS
#define SB_CHANNELS 4
#endif
#if SB_CHANNELS < 1 || SB_CHANNELS > 4
#error "this board wiring drives 1-4 channels on PD4-PD7"
#endif

namespace {

const uint8_t CH_SHIFT = 4;  // channel i = PD(4 + i)
const uint8_t CH_BITS = uint8_t(((1u << SB_CHANNELS) - 1) << CH_SHIFT);

volatile uint32_t g_t1_overflows = 0;  // Timer1 overflows (every 32.768 ms)

// receive ring buffer filled by the RX interrupt (a reply's transmission blocks the main
// loop for a few ms; bytes arriving meanwhile must not be lost)
const uint8_t RX_SIZE = 128;  // power of two
volatile uint8_t g_rx[RX_SIZE];
volatile uint8_t g_rx_head = 0;
volatile uint8_t g_rx_tail = 0;

// Timer1 ticks at F_CPU/8 = 2 MHz; ticks>>1 = microseconds. Must run with interrupts off.
uint32_t micros_locked() {
  uint16_t count = TCNT1;
  uint32_t ovf = g_t1_overflows;
  // an overflow pending but not yet serviced: count has wrapped, ovf not yet incremented
  if ((TIFR1 & _BV(TOV1)) && count < 0x8000) ++ovf;
  uint64_t ticks = (uint64_t(ovf) << 16) | count;
  return uint32_t(ticks >> 1);
}

uint32_t hal_now_us() {
  uint32_t t;
  ATOMIC_BLOCK(ATOMIC_RESTORESTATE) { t = micros_locked(); }
  return t;
}

uint32_t hal_close(uint8_t mask) {
  uint32_t t;
  ATOMIC_BLOCK(ATOMIC_RESTORESTATE) {
    t = micros_locked();
    PORTD |= uint8_t((mask << CH_SHIFT) & CH_BITS);  // all channels in one write
    PORTB |= _BV(PB5);
  }
  return t;
}

void hal_open(uint8_t mask) {
  ATOMIC_BLOCK(ATOMIC_RESTORESTATE) {
    PORTD &= uint8_t(~((mask << CH_SHIFT) & CH_BITS));
    if (!(PORTD & CH_BITS)) PORTB &= uint8_t(~_BV(PB5));
  }
}

void hal_write(const char* data, uint8_t n) {
  for (uint8_t i = 0; i < n; ++i) {
    while (!(UCSR0A & _BV(UDRE0))) {
    }
    UDR0 = uint8_t(data[i]);
  }
}

const sb::Hal HAL = {hal_now_us, hal_close, hal_open, hal_write};

void init_hardware() {
  // outputs low (contacts open) before they become outputs
  PORTD &= uint8_t(~CH_BITS);
  DDRD |= CH_BITS;
  DDRB |= _BV(PB5);
  PORTB &= uint8_t(~_BV(PB5));
  // USART0: double speed, 8N1, RX interrupt
  const uint16_t ubrr = uint16_t((F_CPU + 4UL * SB_BAUD) / (8UL * SB_BAUD) - 1UL);
  UBRR0H = uint8_t(ubrr >> 8);
  UBRR0L = uint8_t(ubrr);
  UCSR0A = _BV(U2X0);
  UCSR0B = _BV(RXEN0) | _BV(TXEN0) | _BV(RXCIE0);
  UCSR0C = _BV(UCSZ01) | _BV(UCSZ00);
  // Timer1: normal mode, prescaler 8, overflow interrupt
  TCCR1A = 0;
  TCCR1B = _BV(CS11);
  TCNT1 = 0;
  TIMSK1 = _BV(TOIE1);
}

}  // namespace

ISR(TIMER1_OVF_vect) { g_t1_overflows = g_t1_overflows + 1; }

ISR(USART_RX_vect) {
  uint8_t status = UCSR0A;
  uint8_t b = UDR0;
  if (status & (_BV(FE0) | _BV(DOR0))) b = 0xFF;  // framing/overrun: poison the line
  uint8_t next = uint8_t((g_rx_head + 1) & (RX_SIZE - 1));
  if (next != g_rx_tail) {
    g_rx[g_rx_head] = b;
    g_rx_head = next;
  }
}

int main() {
  init_hardware();
  sei();
  sb::Box box(HAL, SB_CHANNELS);  // main never returns: lives for ever
  box.banner();
  for (;;) {
    while (g_rx_tail != g_rx_head) {
      uint8_t b = g_rx[g_rx_tail];
      g_rx_tail = uint8_t((g_rx_tail + 1) & (RX_SIZE - 1));
      box.feed(b);
    }
    box.poll();
  }
}
