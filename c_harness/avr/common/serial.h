/*
 * serial.h: what both controller firmwares share (controller/controller.c for one MPAM,
 * effector_controller/effector_controller.c for the three-MPAM end-effector): the Timer5
 * cycle counter, the UART0 ring buffers and their interrupts, the line builder (decimal
 * integers, no '.', the optional "*hh" checksum) and the name tables of the faults, reset
 * causes and rejection reasons. docs/controller.md describes the protocol.
 *
 * Included once, by the firmware's .c after its config.h and <util/setbaud.h>; every
 * function and object is static (one translation unit per firmware). It expects
 * UART_CHECKSUM from config.h.
 */
#ifndef MPAM_COMMON_SERIAL_H
#define MPAM_COMMON_SERIAL_H

/* ------------------------------------------------------ Timer5 cycle counter */

static volatile uint16_t t5_ovf;

ISR(TIMER5_OVF_vect)
{
    t5_ovf++;
}

/* CPU cycles since start (Timer5 at clk/1, 16 bits + overflow count), interrupts off:
 * a pending overflow with a small count is counted here. */
static inline __attribute__((always_inline)) uint32_t cycles_locked(void)
{
    uint16_t c = TCNT5;
    uint16_t o = t5_ovf;
    if ((TIFR5 & _BV(TOV5)) && c < 0x8000u) {
        o++;
    }
    return ((uint32_t)o << 16) | c;
}

/* The same, callable with interrupts on or off. */
__attribute__((noinline))
static uint32_t cycles_now(void)
{
    uint8_t sreg = SREG;
    uint32_t t;
    cli();
    t = cycles_locked();
    SREG = sreg;
    return t;
}

static uint16_t cyc_ovh;                 /* cycles of an empty cycles_now() pair */

static uint16_t cyc_since(uint32_t t0)
{
    uint32_t d = cycles_now() - t0;
    d = d > cyc_ovh ? d - cyc_ovh : 0u;
    return d > 0xffffu ? 0xffffu : (uint16_t)d;
}

/* -------------------------------------------------------------------- UART0 */

#define RX_SIZE 64u                      /* powers of two */
#define TX_SIZE 256u
#define RX_ERR_BITS (_BV(FE0) | _BV(DOR0) | _BV(UPE0))
static volatile uint8_t rx_buf[RX_SIZE];
static volatile uint8_t rx_st[RX_SIZE];  /* per byte: FE0, UPE0 of its frame; DOR0 = bytes
                                            were lost just before it (USART or ring) */
static volatile uint8_t rx_head, rx_tail;
static volatile uint8_t rx_lost;         /* the ring was full: a byte was dropped */
static volatile uint8_t tx_buf[TX_SIZE];
static volatile uint8_t tx_head, tx_tail;
static uint16_t tx_dropped;              /* lines dropped (transmit buffer full) */
static uint8_t cks_mode = UART_CHECKSUM; /* 1: "*hh" required on input, sent on output */

/* The error flags in UCSR0A belong to the frame at the head of the receive FIFO: read
 * them before UDR0. DOR0 set means one or more frames were lost between the previous
 * frame read and this one. */
ISR(USART0_RX_vect)
{
    uint8_t st = (uint8_t)(UCSR0A & RX_ERR_BITS);
    uint8_t c = UDR0;
    uint8_t next = (uint8_t)((rx_head + 1u) & (RX_SIZE - 1u));
    if (next != rx_tail) {
        if (rx_lost) {
            st |= _BV(DOR0);
            rx_lost = 0;
        }
        rx_buf[rx_head] = c;
        rx_st[rx_head] = st;
        rx_head = next;
    } else {
        rx_lost = 1;
    }
}

ISR(USART0_UDRE_vect)
{
    if (tx_head != tx_tail) {
        UDR0 = tx_buf[tx_tail];
        tx_tail = (uint8_t)(tx_tail + 1u);
    } else {
        UCSR0B &= (uint8_t)~_BV(UDRIE0);
    }
}

/* U2X0 and the frame format before UBRR0L: the baud rate takes effect with the UBRR0L
 * write (and simavr computes its byte time then, from the bits set at that moment). */
static void uart_init(void)
{
#if USE_2X
    UCSR0A = _BV(U2X0);
#else
    UCSR0A = 0;
#endif
    UCSR0C = _BV(UCSZ01) | _BV(UCSZ00);  /* 8N1 */
    UBRR0H = UBRRH_VALUE;
    UBRR0L = UBRRL_VALUE;
    UCSR0B = _BV(RXEN0) | _BV(TXEN0) | _BV(RXCIE0);
}

static uint8_t tx_free(void)
{
    return (uint8_t)(TX_SIZE - 1u - (uint8_t)(tx_head - tx_tail));
}

/* Queue a whole line, or nothing if it does not fit (never blocks). */
static uint8_t tx_line(const char *s, uint8_t n)
{
    uint8_t i, h;
    if (n > tx_free()) {
        tx_dropped++;
        return 0;
    }
    h = tx_head;
    for (i = 0; i < n; i++) {
        tx_buf[h] = (uint8_t)s[i];
        h = (uint8_t)(h + 1u);
    }
    tx_head = h;
    UCSR0B |= _BV(UDRIE0);
    return 1;
}

/* Room a periodic telemetry line leaves free in the transmit buffer, so that the reply to a
 * command ('a', 'e', 'f' lines, shorter than this) is not dropped because telemetry filled the
 * buffer first: telemetry yields, replies do not. */
#ifndef TX_REPLY_ROOM
#define TX_REPLY_ROOM 48u
#endif

/* Queue a telemetry line only if TX_REPLY_ROOM bytes stay free after it (else it is dropped). */
static uint8_t tx_telemetry(const char *s, uint8_t n)
{
    if ((uint16_t)n + TX_REPLY_ROOM > (uint16_t)tx_free()) {
        tx_dropped++;
        return 0;
    }
    return tx_line(s, n);
}

/* Queue a line, waiting for room (start-up and end of run only). */
static void tx_line_wait(const char *s, uint8_t n)
{
    while (n > tx_free()) {
    }
    tx_line(s, n);
}

/* Line builder: decimal integers separated by spaces, no '.' anywhere. LINE_BYTES (the
 * firmware may raise it before including this file) must stay below 256. */
#ifndef LINE_BYTES
#define LINE_BYTES 124
#endif
typedef struct {
    char b[LINE_BYTES];
    uint8_t n;
} line_t;

static void ln_start(line_t *l, char tag)
{
    l->b[0] = tag;
    l->n = 1;
}

static void ln_str_P(line_t *l, const char *s)
{
    char c;
    while ((c = (char)pgm_read_byte(s++)) != '\0' && l->n < sizeof l->b - 5u) {
        l->b[l->n++] = c;
    }
}

/* Decimal digits by repeated subtraction of powers of ten, in 16-bit arithmetic below
 * 65536 (avr-libc's ultoa divides: ~330 cycles per digit). */
static const uint32_t pow10_32[6] PROGMEM = {
    1000000000UL, 100000000UL, 10000000UL, 1000000UL, 100000UL, 10000UL
};
static const uint16_t pow10_16[4] PROGMEM = {10000u, 1000u, 100u, 10u};

static void ln_digits(line_t *l, uint32_t v)
{
    uint8_t i = 0, started = 0;
    uint16_t w;
    if (v > 0xffffUL) {
        for (; i < 6u; i++) {
            uint32_t p = pgm_read_dword(&pow10_32[i]);
            char d = '0';
            while (v >= p) {
                v -= p;
                d++;
            }
            if (d != '0' || started) {
                l->b[l->n++] = d;
                started = 1;
            }
        }
        i = 1;                           /* v < 10000 now: continue with 1000 */
    }
    w = (uint16_t)v;
    for (; i < 4u; i++) {
        uint16_t p = pgm_read_word(&pow10_16[i]);
        char d = '0';
        while (w >= p) {
            w -= p;
            d++;
        }
        if (d != '0' || started) {
            l->b[l->n++] = d;
            started = 1;
        }
    }
    l->b[l->n++] = (char)('0' + (uint8_t)w);
}

/* room for 13 characters is kept, plus 4 for ln_end's "*hh\n" */
static void ln_u32(line_t *l, uint32_t v)
{
    if (l->n + 12u + 4u > sizeof l->b) {
        return;
    }
    l->b[l->n++] = ' ';
    ln_digits(l, v);
}

static void ln_i32(line_t *l, int32_t v)
{
    if (l->n + 13u + 4u > sizeof l->b) {
        return;
    }
    l->b[l->n++] = ' ';
    if (v < 0) {
        l->b[l->n++] = '-';
        ln_digits(l, (uint32_t)0 - (uint32_t)v);
    } else {
        ln_digits(l, (uint32_t)v);
    }
}

static char hex_digit(uint8_t v)
{
    return (char)(v < 10u ? (uint8_t)('0' + v) : (uint8_t)('A' - 10u + v));
}

static uint8_t xor_sum(const char *s, uint8_t n)
{
    uint8_t x = 0;
    while (n--) {
        x ^= (uint8_t)*s++;
    }
    return x;
}

/* End the line: "*hh" (XOR of all bytes before '*', NMEA style) in checksum mode, '\n'. */
static uint8_t ln_end(line_t *l)
{
    if (cks_mode) {
        uint8_t x = xor_sum(l->b, l->n);
        l->b[l->n++] = '*';
        l->b[l->n++] = hex_digit((uint8_t)(x >> 4));
        l->b[l->n++] = hex_digit((uint8_t)(x & 15u));
    }
    l->b[l->n++] = '\n';
    return l->n;
}

static int32_t round_i32(float x)
{
    if (x >= 2.0e9f) {
        return 2000000000L;
    }
    if (x <= -2.0e9f) {
        return -2000000000L;
    }
    return (int32_t)(x >= 0.0f ? x + 0.5f : x - 0.5f);
}

/* Space-separated names of the set bits of v (tables in program memory). */
static void ln_names(line_t *l, uint8_t v, const char *const *names_P, uint8_t n)
{
    uint8_t i;
    for (i = 0; i < n; i++) {
        if (v & (uint8_t)(1u << i)) {
            ln_str_P(l, (const char *)pgm_read_word(&names_P[i]));
        }
    }
}

static const char fn0[] PROGMEM = " sensor_low";
static const char fn1[] PROGMEM = " sensor_high";
static const char fn2[] PROGMEM = " overpressure";
static const char fn3[] PROGMEM = " no_rise";
static const char fn4[] PROGMEM = " watchdog_reset";
static const char fn5[] PROGMEM = " brownout_reset";
static const char *const fault_names[6] PROGMEM = {fn0, fn1, fn2, fn3, fn4, fn5};

static const char rn0[] PROGMEM = " power_on";
static const char rn1[] PROGMEM = " external";
static const char rn2[] PROGMEM = " brown_out";
static const char rn3[] PROGMEM = " watchdog";
static const char rn4[] PROGMEM = " jtag";
static const char *const reset_names[5] PROGMEM = {rn0, rn1, rn2, rn3, rn4};

static const char en1[] PROGMEM = " framing";
static const char en2[] PROGMEM = " overrun";
static const char en3[] PROGMEM = " bad_byte";
static const char en4[] PROGMEM = " too_long";
static const char en5[] PROGMEM = " timeout";
static const char en6[] PROGMEM = " bad_number";
static const char en7[] PROGMEM = " unknown_command";
static const char en8[] PROGMEM = " checksum";
static const char en9[] PROGMEM = " no_checksum";
static const char en10[] PROGMEM = " fault_latched";
static const char en11[] PROGMEM = " fault_active";
static const char *const error_names[11] PROGMEM = {
    en1, en2, en3, en4, en5, en6, en7, en8, en9, en10, en11
};

#endif /* MPAM_COMMON_SERIAL_H */
