/*
 * What the AVR test harness (harness.c, actuator and -DHARNESS_EFFECTOR) uses: UART0 output,
 * Timer1 timing with an overflow counter, the overflow-ISR cost calibration, the
 * stack painting, and the end of the run. Included by the harness after its scene
 * header; every function is static (inline where a variant may not use it).
 *
 * Timing: Timer1 at clk/1 plus an overflow counter (TIMER1_OVF ISR). TIMER_STOP turns
 * interrupts off first so an overflow after the TCNT1 read is not counted by the ISR; a
 * pending TOV1 with a small count means the overflow happened before the read.
 */
#ifndef HARNESS_COMMON_H
#define HARNESS_COMMON_H

#include <stdint.h>
#include <string.h>
#include <avr/io.h>
#include <avr/interrupt.h>
#include <avr/pgmspace.h>
#include <avr/sleep.h>
#include <util/delay_basic.h>

/* ---------------------------------------------------------------- UART0 */

static void uart_init(void)
{
    UBRR0H = 0;
    UBRR0L = 0;                 /* U2X: 16 MHz / 8 = 2 Mbaud (simavr does not care) */
    UCSR0A = _BV(U2X0);
    UCSR0B = _BV(TXEN0);
    UCSR0C = _BV(UCSZ01) | _BV(UCSZ00);   /* 8N1 */
}

static void uart_putc(char c)
{
    while (!(UCSR0A & _BV(UDRE0))) {
    }
    UDR0 = (uint8_t)c;
}

static void uart_puts_P(const char *s)
{
    char c;
    while ((c = (char)pgm_read_byte(s++)) != '\0') {
        uart_putc(c);
    }
}

static void put_hex32(uint32_t w)
{
    static const char digits[] PROGMEM = "0123456789abcdef";
    int8_t sh;
    for (sh = 28; sh >= 0; sh -= 4) {
        uart_putc((char)pgm_read_byte(&digits[(uint8_t)(w >> sh) & 0x0fu]));
    }
}

/* ' ' and the 8 hex digits of a float's IEEE-754 bit pattern (exact, no printf). */
static void put_real(float x)
{
    uint32_t w;
    memcpy(&w, &x, sizeof w);
    uart_putc(' ');
    put_hex32(w);
}

static void put_digits(uint32_t v)
{
    char buf[10];
    uint8_t n = 0;
    do {
        buf[n++] = (char)('0' + (uint8_t)(v % 10u));
        v /= 10u;
    } while (v != 0u);
    while (n > 0u) {
        uart_putc(buf[--n]);
    }
}

static void put_u32(uint32_t v)
{
    uart_putc(' ');
    put_digits(v);
}

static void put_int(int v)
{
    uart_putc(' ');
    if (v < 0) {
        uart_putc('-');
        put_digits((uint32_t)(-(int32_t)v));
    } else {
        put_digits((uint32_t)v);
    }
}

/* --------------------------------------------------------------- Timer1 */

static volatile uint16_t t1_ovf;
static uint16_t last_ovf;      /* overflows counted by the last TIMER_STOP */

ISR(TIMER1_OVF_vect)
{
    t1_ovf++;
}

#define TIMER_START()              \
    do {                           \
        TCCR1B = 0;                \
        TCCR1A = 0;                \
        TCNT1 = 0;                 \
        t1_ovf = 0;                \
        TIFR1 = _BV(TOV1);         \
        TCCR1B = _BV(CS10);        \
    } while (0)

#define TIMER_STOP(dst)                                       \
    do {                                                      \
        uint16_t c_, o_;                                      \
        cli();                                                \
        c_ = TCNT1;                                           \
        TCCR1B = 0;                                           \
        o_ = t1_ovf;                                          \
        if ((TIFR1 & _BV(TOV1)) && c_ < 0x8000u) {            \
            o_++;                                             \
        }                                                     \
        TIFR1 = _BV(TOV1);                                    \
        sei();                                                \
        last_ovf = o_;                                        \
        (dst) = ((uint32_t)o_ << 16) | c_;                    \
    } while (0)

static uint32_t sub_sat(uint32_t a, uint32_t b)
{
    return (a > b) ? (a - b) : 0u;
}

/* Cost of one TIMER1_OVF interrupt (response + ISR + reti), calibrated by timing a
 * 4-cycle/iteration delay loop once without and once with overflows. */
#define SPIN_REPS 8u
__attribute__((noinline, noclone))
static uint32_t time_spin(uint16_t n)
{
    uint32_t t;
    uint8_t k;
    TIMER_START();
    for (k = 0; k < SPIN_REPS; k++) {
        _delay_loop_2(n);
    }
    TIMER_STOP(t);
    return t;
}

static uint32_t isr_overflow_cost(void)
{
    /* n = 1: 4*1-1 cycles per rep; n = 0: 65536 iterations, 4*65536-1 cycles. */
    uint32_t t_short = time_spin(1u);
    uint32_t t_long = time_spin(0u);
    uint16_t n_ovf = last_ovf;
    uint32_t extra = sub_sat(t_long, t_short + SPIN_REPS * 4ul * 65535ul);
    return n_ovf ? (extra + n_ovf / 2u) / n_ovf : 0u;
}

/* ---------------------------------------------------------------- stack */

extern uint8_t __heap_start;
#define STACK_PAINT 0xa5u

static uint16_t sp_call;       /* SP just before the timed indirect call */

/* Paint the free RAM between the end of .bss and the stack pointer of the caller
 * (call with interrupts off, first thing in main). Inline, so SP is main()'s own. */
#define STACK_PAINT_BELOW(sp_main)                                  \
    do {                                                            \
        volatile uint8_t *p_ = &__heap_start;                       \
        (sp_main) = SP;                                             \
        while ((uint16_t)p_ < (sp_main)) {                          \
            *p_++ = STACK_PAINT;                                    \
        }                                                           \
    } while (0)

/* "s <below_main> <below_call>": peak stack, from the lowest painted byte overwritten. */
static void stack_report(uint16_t sp_main)
{
    volatile uint8_t *p = &__heap_start;
    uint16_t low;
    while ((uint16_t)p < sp_main && *p == STACK_PAINT) {
        p++;
    }
    low = (uint16_t)p;
    uart_putc('s');
    put_u32(low < sp_main ? (uint32_t)(sp_main - low + 1u) : 0u);
    put_u32((low < sp_call && sp_call != 0u) ? (uint32_t)(sp_call - low + 1u) : 0u);
    uart_putc('\n');
}

/* "o <overhead_fwd> <overhead_inv> <isr_cycles>" */
static void calibration_report(uint32_t ovh_f, uint32_t ovh_i, uint32_t isr_cost)
{
    uart_putc('o');
    put_u32(ovh_f);
    put_u32(ovh_i);
    put_u32(isr_cost);
    uart_putc('\n');
}

/* "done", then cli(); sleep_cpu(): simavr exits on sleep with interrupts off. */
static void harness_finish(void)
{
    uart_puts_P(PSTR("done\n"));
    /* Let the last byte reach the transmitter before stopping (simavr emits a byte
     * when UDR0 is written; on hardware one would also wait for TXC0). */
    while (!(UCSR0A & _BV(UDRE0))) {
    }
    cli();
    set_sleep_mode(SLEEP_MODE_PWR_DOWN);
    sleep_enable();
    for (;;) {
        sleep_cpu();
    }
}

#endif /* HARNESS_COMMON_H */
