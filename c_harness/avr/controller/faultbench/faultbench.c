/*
 * faultbench.c: fault-injection bench for the MPAM controller firmware.
 *
 * Runs the unmodified controller image (controller.elf, the one `make hex` builds) on an
 * ATmega2560 simulated by libsimavr, injects UART bytes and transducer voltages on a timed
 * script, optionally closes the loop through a first-order pneumatic plant, and records
 * the two valve outputs, the UART output and resets with their CPU cycle.
 *
 *     faultbench_driver [-v] controller.elf script.txt > record.txt
 *
 * (make -C c_harness/avr/controller faultbench builds it next to controller.elf; -v
 * passes simavr's warnings and traces to stderr.)
 *
 * Nothing is compiled into the firmware for the bench: every fault is applied from the
 * outside, at the pins (ADC0, RXD0), at the plant, or, for a hung CPU, by forcing the
 * program counter (as a debugger or a runaway jump would).
 *
 * Script (one item per line, '#' starts a comment). Settings, anywhere:
 *     end_us <t>                 end of the run (required)
 *     plant <0|1>                closed loop through the plant below (default 1)
 *     p0 <Pa> | supply <Pa> | tau <s> | k_in <x> | k_out <x> | k_leak <x>
 *                                the plant: dp/dt = (k_in d_in (supply - p) - k_out d_out p
 *                                - k_leak p) / tau, integrated every 100 us (defaults: the
 *                                firmware's PLANT_SIM constants, 0 Pa, 1 MPa, 50 ms, 1, 1, 0.01)
 *     xdcr_fs <Pa> | xdcr_min <f> | xdcr_span <f>   transducer (defaults: config.h's)
 *     vcc_mv <mV>                supply = AVCC = ADC reference (default 5000)
 *     byte_cycles <n>            minimum spacing of injected UART bytes (default: the
 *                                byte time simavr's USART0 uses, and at least 1389 =
 *                                115200 baud 8N1)
 *     log_p_us <t>               also print the plant pressure every t us (0 = off)
 * Events, in any order:
 *     <t_us> adc <mV>            transducer output forced to mV (stuck, open = 0, short = vcc)
 *     <t_us> adc freeze          transducer output stuck at its present value
 *     <t_us> adc plant           transducer follows the plant again
 *     <t_us> uart <text>         bytes queued for RXD0, paced by byte_cycles; C escapes
 *                                \n \r \t \\ \xhh (so \x00 is a NUL), the rest verbatim
 *     <t_us> uart_fe <hh>        one byte received with a framing error
 *     <t_us> uart_lost <hh>      one byte lost in an overrun: not delivered; the next byte
 *                                is delivered with DOR0 set, as the ATmega2560 reports it
 *                                (the flag travels with the frame after the lost one)
 *     <t_us> hang <pc> <i>       program counter forced to byte address pc (hex), which
 *                                must hold `rjmp .`; i = 0 also clears the I flag (a CPU
 *                                hung with interrupts off), i = 1 leaves it (main loop hung)
 *     <t_us> plant_p <Pa>        plant pressure set
 *     <t_us> valve_in_stuck <d>  the inflate valve passes duty d (0..1) whatever its pin
 *                                says (0: stuck closed, or the supply lost); d < 0 releases it
 *     <t_us> valve_out_stuck <d> the same for the bleed valve
 *
 * Record (stdout), times in CPU cycles (16 per us):
 *     V <cycle> <inflate 1e-4> <bleed 1e-4> <d>  valve outputs changed (register level,
 *                                             below); d: bit 0 = D6, bit 1 = D7 driven
 *                                             (output), 0 = input (pull-down)
 *     I <cycle> <hh> [fe] [dor]               one byte delivered to RXD0 (with its errors)
 *     L <cycle> <hh>                          one byte lost (uart_lost)
 *     U <cycle_first> <cycle_last> <text>     one line sent on TXD0 (non-printables \xhh)
 *     E <cycle> <event...>                    a script event applied
 *     R <cycle>                               the MCU was reset (program counter to 0)
 *     A <cycle>                               the ADC's sample and hold took the voltage
 *                                             (an event at this cycle is seen by it)
 *     K <cycle>                               the next instruction is WDR (watchdog reset)
 *     P <cycle> <Pa>                          plant pressure (log_p_us)
 *     W <cycle> <text>                        a warning from the bench (also: both valves
 *                                             open, at any instant, not debounced)
 *     X <cycle> <state> <max plant Pa>        end of run
 *
 * Valve outputs are computed from the Timer4 and port H registers after every
 * instruction: pin D6 (PH3, OC4A) = inflate, D7 (PH4, OC4B) = bleed. An input pin is
 * closed (the wiring's pull-down); a pin disconnected from the timer follows PORTH; a pin
 * driven by fast PWM (mode 14, TOP = ICR4) has duty min(OCR + 1, TOP + 1) / (TOP + 1)
 * (non-inverting). A change is recorded once it has held for 8 cycles (the two byte writes
 * of a 16-bit register are one change). OCR4x is double buffered in fast PWM, so the pin
 * takes a new duty at the end of the running PWM period (at most TOP + 1 cycles later);
 * closing (pin disconnected) acts at once.
 *
 * The transducer is sampled like the ATmega2560's ADC: at each conversion start the
 * bench holds the voltage of 1.5 ADC clocks later (sample and hold) and converts it to
 * floor(1024 V / Vref); it then hands simavr the voltage that simavr's own conversion
 * (mV * 1023 / Vref) turns into that code.
 */
#define _DEFAULT_SOURCE
#include <ctype.h>
#include <math.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "sim_avr.h"
#include "sim_elf.h"
#include "sim_irq.h"
#include "sim_cycle_timers.h"
#include "avr_uart.h"
#include "avr_adc.h"

DEFINE_FIFO(uint16_t, uart_fifo);   /* accessors of simavr's USART input FIFO (avr_uart.h) */

#define F_CPU 16000000u
#define CYC_PER_US 16u

/* ATmega2560 data-space addresses (avr/iom2560.h) */
#define A_UCSR0A 0xC0
#define A_TCCR4A 0xA0
#define A_TCCR4B 0xA1
#define A_ICR4L 0xA6
#define A_OCR4AL 0xA8
#define A_OCR4BL 0xAA
#define A_DDRH 0x101
#define A_PORTH 0x102
#define B_DOR0 3
#define PIN_IN 3  /* PH3 = OC4A = D6 */
#define PIN_OUT 4 /* PH4 = OC4B = D7 */

/* ------------------------------------------------------------------ settings */

static struct {
    uint64_t end_cyc;
    int plant;
    double p0, supply, tau, k_in, k_out, k_leak;
    double fs, omin, ospan;
    int vcc_mv;
    uint64_t byte_cycles;
    uint64_t log_p_cyc;
} cfg = {
    0, 1, 0.0, 1.0e6, 0.05, 1.0, 1.0, 0.01, 1034214.0, 0.10, 0.80, 5000, 0, 0,
};

/* ------------------------------------------------------------------- events */

enum ev_kind {
    EV_ADC_MV, EV_ADC_FREEZE, EV_ADC_PLANT, EV_UART, EV_UART_FE, EV_UART_LOST, EV_HANG,
    EV_PLANT_P, EV_VALVE_STUCK, EV_VALVE_OUT_STUCK,
};

typedef struct {
    uint64_t cyc;
    int kind;
    double x;
    unsigned a, b;
    unsigned char *bytes;
    size_t n;
    int line;
    char *text;
} event_t;

static event_t *evs;
static size_t n_evs, next_ev;

/* UART input queue: byte | 0x100 = framing error, | 0x200 = lost in an overrun */
#define Q_FE 0x100u
#define Q_LOST 0x200u
static uint16_t *uq;
static size_t uq_n, uq_cap, uq_head;
static uint64_t uq_next_cyc;       /* earliest time of the next delivery */
static int dor_pending;            /* the next delivered byte carries DOR0 */

/* ------------------------------------------------------------------- state */

static avr_t *avr;
static avr_uart_t *uart0;
static avr_irq_t *irq_adc0, *irq_rx;
static double plant_p, plant_pmax;
static int sensor_mode;            /* 0 plant, 1 forced (sensor_mv) */
static double sensor_mv;
static double valve_in_stuck = -1.0, valve_out_stuck = -1.0;
static uint64_t plant_last_cyc, log_next_cyc;
static uint64_t sh_cyc;            /* pending sample-and-hold instant (0 = none) */
static int hang_pending;
static unsigned hang_pc, hang_irq;
static int verbose;

static void die(const char *msg, int line)
{
    if (line > 0) {
        fprintf(stderr, "faultbench: script line %d: %s\n", line, msg);
    } else {
        fprintf(stderr, "faultbench: %s\n", msg);
    }
    exit(2);
}

/* ---------------------------------------------------------------- the valves */

static unsigned reg16(unsigned lo)
{
    return (unsigned)avr->data[lo] | ((unsigned)avr->data[lo + 1] << 8);
}

/* Duty of one valve pin in 1e-4 (0..10000); -1 if the timer mode is not one the
 * firmware uses (then reported as a warning). */
static int pin_duty(int pin, int com_shift, unsigned ocr_lo)
{
    uint8_t ddr = avr->data[A_DDRH], port = avr->data[A_PORTH];
    uint8_t tccra = avr->data[A_TCCR4A], tccrb = avr->data[A_TCCR4B];
    unsigned com = (tccra >> com_shift) & 3u;
    unsigned wgm = (tccra & 3u) | ((tccrb >> 1) & 0x0cu);
    unsigned top, hi;
    if (!(ddr & (1u << pin))) {
        return 0;                                   /* input: the pull-down closes it */
    }
    if (com == 0 || com == 1) {                     /* disconnected (COM 01: port in mode 14) */
        return (port & (1u << pin)) ? 10000 : 0;
    }
    if (wgm != 14 || (tccrb & 7u) == 0) {
        return -1;
    }
    top = reg16(A_ICR4L);
    hi = reg16(ocr_lo) + 1u;
    if (hi > top + 1u) {
        hi = top + 1u;
    }
    if (com == 3) {
        hi = top + 1u - hi;
    }
    return (int)((hi * 10000ull + (top + 1u) / 2u) / (top + 1u));
}

static void plant_advance(void);
static int cur_in, cur_out;                /* the outputs now (as of the last change) */
static int v_rec_in = -2, v_rec_out = -2;  /* last recorded */
static int v_cand_in = -2, v_cand_out = -2, v_cand_ddr = -1, v_rec_ddr = -1;
static uint64_t v_cand_cyc;
static uint8_t v_snap[10];
static int v_snap_valid;

static void valves_check(void)
{
    static const unsigned addr[10] = {
        A_DDRH, A_PORTH, A_TCCR4A, A_TCCR4B, A_ICR4L, A_ICR4L + 1,
        A_OCR4AL, A_OCR4AL + 1, A_OCR4BL, A_OCR4BL + 1,
    };
    uint8_t snap[10];
    for (int i = 0; i < 10; i++) {
        snap[i] = avr->data[addr[i]];
    }
    if (!v_snap_valid || memcmp(snap, v_snap, sizeof snap) != 0) {
        int in = pin_duty(PIN_IN, 6, A_OCR4AL);
        int out = pin_duty(PIN_OUT, 4, A_OCR4BL);
        if (cfg.plant) {
            plant_advance();                       /* up to now with the old outputs */
        }
        if (in > 0 && out > 0 && !(cur_in > 0 && cur_out > 0)) {
            printf("W %llu both valves open\n", (unsigned long long)avr->cycle);
        }
        cur_in = in;
        cur_out = out;
        memcpy(v_snap, snap, sizeof snap);
        v_snap_valid = 1;
        int ddr = (snap[0] >> PIN_IN) & 3;
        if (in != v_cand_in || out != v_cand_out || ddr != v_cand_ddr) {
            v_cand_in = in;
            v_cand_out = out;
            v_cand_ddr = ddr;
            v_cand_cyc = avr->cycle;
        }
    }
    if ((v_cand_in != v_rec_in || v_cand_out != v_rec_out || v_cand_ddr != v_rec_ddr)
        && avr->cycle - v_cand_cyc >= 8) {
        v_rec_in = v_cand_in;
        v_rec_out = v_cand_out;
        v_rec_ddr = v_cand_ddr;
        if (v_rec_in < 0 || v_rec_out < 0) {
            printf("W %llu valve timer in a mode the bench does not model\n",
                   (unsigned long long)v_cand_cyc);
        }
        printf("V %llu %d %d %d\n", (unsigned long long)v_cand_cyc, v_rec_in, v_rec_out,
               v_rec_ddr);
    }
}

/* ----------------------------------------------------------- plant and sensor */

static double valve_frac(int d)
{
    return d < 0 ? 0.0 : d / 10000.0;
}

static void plant_advance(void)
{
    /* integrate from plant_last_cyc to now with the valve outputs as they have been
     * since (valves_check() calls this before every change), in steps of 100 us */
    while (plant_last_cyc < avr->cycle) {
        uint64_t step = avr->cycle - plant_last_cyc;
        double dt, d_in, d_out, p = plant_p;
        if (step > 100u * CYC_PER_US) {
            step = 100u * CYC_PER_US;
        }
        dt = (double)step / F_CPU;
        d_in = valve_in_stuck >= 0.0 ? valve_in_stuck : valve_frac(cur_in);
        d_out = valve_out_stuck >= 0.0 ? valve_out_stuck : valve_frac(cur_out);
        p += (cfg.k_in * d_in * (cfg.supply - p) - cfg.k_out * d_out * p - cfg.k_leak * p)
             * (dt / cfg.tau);
        if (p < 0.0) {
            p = 0.0;
        }
        plant_p = p;
        if (p > plant_pmax) {
            plant_pmax = p;
        }
        plant_last_cyc += step;
    }
}

static double sensor_now_mv(void)
{
    if (sensor_mode) {
        return sensor_mv;
    }
    return cfg.vcc_mv * (cfg.omin + cfg.ospan * plant_p / cfg.fs);
}

/* Hold the transducer voltage for the conversion in progress. */
static void sample_and_hold(void)
{
    double v;
    if (cfg.plant) {
        plant_advance();
    }
    v = sensor_now_mv();
    long code = (long)floor(v * 1024.0 / cfg.vcc_mv);
    uint32_t mv;
    if (code < 0) {
        code = 0;
    } else if (code > 1023) {
        code = 1023;
    }
    /* smallest integer mV that simavr's floor(mV * 1023 / Vref) maps to this code */
    mv = (uint32_t)((code * (long)cfg.vcc_mv + 1022) / 1023);
    avr_raise_irq(irq_adc0, mv);
}

static void arm_bench_timer(void);

/* simavr raises ADC_IRQ_OUT_TRIGGER when a conversion starts */
static void adc_trigger_hook(struct avr_irq_t *irq, uint32_t value, void *param)
{
    (void)irq;
    (void)value;
    (void)param;
    sh_cyc = avr->cycle + 192u;   /* 1.5 ADC clocks at clk/128 */
    arm_bench_timer();            /* wake exactly then */
}

/* ------------------------------------------------------------------- UART */

static char uline[512];
static size_t uline_n;
static uint64_t uline_first;

static void uart_out_hook(struct avr_irq_t *irq, uint32_t value, void *param)
{
    uint8_t c = (uint8_t)value;
    (void)irq;
    (void)param;
    if (uline_n == 0) {
        uline_first = avr->cycle;
    }
    if (c == '\n') {
        uline[uline_n] = '\0';
        printf("U %llu %llu %s\n", (unsigned long long)uline_first,
               (unsigned long long)avr->cycle, uline);
        uline_n = 0;
        return;
    }
    if (uline_n + 5 >= sizeof uline) {
        return;
    }
    if (c >= 0x20 && c < 0x7f && c != '\\') {
        uline[uline_n++] = (char)c;
    } else {
        uline_n += (size_t)sprintf(uline + uline_n, "\\x%02x", c);
    }
}

static void uq_push(uint16_t v)
{
    if (uq_n == uq_cap) {
        uq_cap = uq_cap ? 2 * uq_cap : 256;
        uq = realloc(uq, uq_cap * sizeof *uq);
        if (!uq) {
            die("out of memory", 0);
        }
    }
    uq[uq_n++] = v;
}

static uint64_t byte_time(void)
{
    uint64_t t = cfg.byte_cycles;
    if (t == 0) {
        t = uart0->cycles_per_byte;
        if (t < 1389) {
            t = 1389;
        }
    }
    return t;
}

/* simavr 1.6 queues the USART receive interrupt once per byte time (its receive pump),
 * and servicing it removes it from the queue although RXC stays set: after any
 * interrupt latency (the tick ISR), bytes it holds would be read one per byte time only,
 * and its FIFO would never catch up. The ATmega2560's RXC interrupt is level-sensitive:
 * it stays pending while RXC is set. This re-queues it after each instruction while RXC
 * is set, bytes wait and the receive ISR is not running (simavr still limits reads to
 * about two per byte time, like the two-byte hardware FIFO). */
static void rxc_level(void)
{
    avr_int_vector_t *v = &uart0->rxc;
    if (v->pending || !avr_regbit_get(avr, v->raised) || uart_fifo_isempty(&uart0->input)) {
        return;
    }
    for (int i = 0; i < avr->interrupts.running_ptr; i++) {
        if (avr->interrupts.running[i] == v) {
            return;
        }
    }
    avr_raise_interrupt(avr, v);
}

/* Deliver the queued bytes that are due. */
static void uart_pump(void)
{
    while (uq_head < uq_n && avr->cycle >= uq_next_cyc) {
        uint16_t v = uq[uq_head];
        if (v & Q_LOST) {
            printf("L %llu %02x\n", (unsigned long long)avr->cycle, v & 0xffu);
            uq_head++;
            dor_pending = 1;
            uq_next_cyc = avr->cycle + byte_time();
            continue;
        }
        if (dor_pending && !uart_fifo_isempty(&uart0->input)) {
            /* DOR0 must travel with this frame: wait until the ones before are read */
            uq_next_cyc = avr->cycle + 16u;
            return;
        }
        if (uart_fifo_isfull(&uart0->input)) {
            printf("W %llu simavr UART input FIFO full: delivery delayed\n",
                   (unsigned long long)avr->cycle);
            uq_next_cyc = avr->cycle + byte_time();
            return;
        }
        printf("I %llu %02x%s%s\n", (unsigned long long)avr->cycle, v & 0xffu,
               (v & Q_FE) ? " fe" : "", dor_pending ? " dor" : "");
        avr_raise_irq(irq_rx, (v & 0xffu) | ((v & Q_FE) ? UART_INPUT_FE : 0u));
        if (dor_pending) {
            avr->data[A_UCSR0A] |= (uint8_t)(1u << B_DOR0);
            dor_pending = 0;
        }
        uq_head++;
        uq_next_cyc = avr->cycle + byte_time();
    }
}

/* ----------------------------------------------------------------- events */

static void apply_event(event_t *e)
{
    printf("E %llu %s\n", (unsigned long long)avr->cycle, e->text);
    switch (e->kind) {
    case EV_ADC_MV:
        plant_advance();
        sensor_mode = 1;
        sensor_mv = e->x;
        break;
    case EV_ADC_FREEZE:
        plant_advance();
        sensor_mv = sensor_now_mv();
        sensor_mode = 1;
        break;
    case EV_ADC_PLANT:
        sensor_mode = 0;
        break;
    case EV_UART:
        for (size_t i = 0; i < e->n; i++) {
            uq_push(e->bytes[i]);
        }
        if (uq_next_cyc < avr->cycle) {
            uq_next_cyc = avr->cycle;
        }
        break;
    case EV_UART_FE:
        uq_push((uint16_t)(e->a | Q_FE));
        if (uq_next_cyc < avr->cycle) {
            uq_next_cyc = avr->cycle;
        }
        break;
    case EV_UART_LOST:
        uq_push((uint16_t)(e->a | Q_LOST));
        if (uq_next_cyc < avr->cycle) {
            uq_next_cyc = avr->cycle;
        }
        break;
    case EV_HANG:
        hang_pending = 1;
        hang_pc = e->a;
        hang_irq = e->b;
        break;
    case EV_PLANT_P:
        plant_advance();
        plant_p = e->x;
        if (plant_p > plant_pmax) {
            plant_pmax = plant_p;
        }
        break;
    case EV_VALVE_STUCK:
        plant_advance();
        valve_in_stuck = e->x;
        break;
    case EV_VALVE_OUT_STUCK:
        plant_advance();
        valve_out_stuck = e->x;
        break;
    default:
        break;
    }
}

/* The bench's own wake-up: a simavr cycle timer at the next thing due, so that a
 * sleeping CPU does not skip over an event. */
static uint64_t next_due(void)
{
    uint64_t t = cfg.end_cyc;
    if (next_ev < n_evs && evs[next_ev].cyc < t) {
        t = evs[next_ev].cyc;
    }
    if (uq_head < uq_n && uq_next_cyc < t) {
        t = uq_next_cyc;
    }
    if (sh_cyc && sh_cyc < t) {
        t = sh_cyc;
    }
    if (cfg.plant && plant_last_cyc + 100u * CYC_PER_US < t) {
        t = plant_last_cyc + 100u * CYC_PER_US;
    }
    if (cfg.log_p_cyc && log_next_cyc < t) {
        t = log_next_cyc;
    }
    return t;
}

static avr_cycle_count_t bench_tick(struct avr_t *a, avr_cycle_count_t when, void *param)
{
    uint64_t t;
    (void)a;
    (void)when;
    (void)param;
    while (next_ev < n_evs && evs[next_ev].cyc <= avr->cycle) {
        apply_event(&evs[next_ev++]);
    }
    if (cfg.plant) {
        plant_advance();
    }
    if (cfg.log_p_cyc && avr->cycle >= log_next_cyc) {
        printf("P %llu %.0f\n", (unsigned long long)avr->cycle, plant_p);
        log_next_cyc += cfg.log_p_cyc;
    }
    if (sh_cyc && avr->cycle >= sh_cyc) {
        sh_cyc = 0;
        sample_and_hold();
        printf("A %llu\n", (unsigned long long)avr->cycle);
    }
    uart_pump();
    t = next_due();
    return t > avr->cycle ? t : avr->cycle + 1;
}

static void arm_bench_timer(void)
{
    uint64_t t = next_due();
    avr_cycle_timer_register(avr, t > avr->cycle ? t - avr->cycle : 1, bench_tick, NULL);
}

/* ------------------------------------------------------------------ script */

static char *xstrdup(const char *s)
{
    char *d = malloc(strlen(s) + 1);
    if (!d) {
        die("out of memory", 0);
    }
    strcpy(d, s);
    return d;
}

static unsigned char *unescape(const char *s, size_t *n, int line)
{
    unsigned char *b = malloc(strlen(s) + 1);
    size_t k = 0;
    if (!b) {
        die("out of memory", 0);
    }
    while (*s) {
        if (*s != '\\') {
            b[k++] = (unsigned char)*s++;
            continue;
        }
        s++;
        switch (*s) {
        case 'n': b[k++] = '\n'; s++; break;
        case 'r': b[k++] = '\r'; s++; break;
        case 't': b[k++] = '\t'; s++; break;
        case '\\': b[k++] = '\\'; s++; break;
        case 's': b[k++] = ' '; s++; break;
        case 'x':
            if (isxdigit((unsigned char)s[1]) && isxdigit((unsigned char)s[2])) {
                char h[3] = {s[1], s[2], 0};
                b[k++] = (unsigned char)strtoul(h, NULL, 16);
                s += 3;
                break;
            }
            /* fall through */
        default:
            die("bad escape in uart text", line);
        }
    }
    *n = k;
    return b;
}

static int ev_cmp(const void *a, const void *b)
{
    const event_t *x = a, *y = b;
    if (x->cyc != y->cyc) {
        return x->cyc < y->cyc ? -1 : 1;
    }
    return x->line - y->line;      /* stable: script order at equal times */
}

static void read_script(const char *path)
{
    FILE *f = fopen(path, "r");
    char buf[16384];
    int line = 0;
    size_t cap = 0;
    if (!f) {
        die("cannot open the script", 0);
    }
    while (fgets(buf, sizeof buf, f)) {
        char *s = buf, *nl, key[32], arg[32];
        double t_us, x;
        event_t e;
        line++;
        nl = strchr(s, '\n');
        if (nl) {
            *nl = '\0';
        }
        while (isspace((unsigned char)*s)) {
            s++;
        }
        if (*s == '#' || *s == '\0') {
            continue;
        }
        if (!isdigit((unsigned char)*s)) {             /* a setting */
            if (sscanf(s, "%31s %lf", key, &x) != 2) {
                die("expected <setting> <value>", line);
            }
            if (!strcmp(key, "end_us")) cfg.end_cyc = (uint64_t)(x * CYC_PER_US);
            else if (!strcmp(key, "plant")) cfg.plant = x != 0.0;
            else if (!strcmp(key, "p0")) cfg.p0 = x;
            else if (!strcmp(key, "supply")) cfg.supply = x;
            else if (!strcmp(key, "tau")) cfg.tau = x;
            else if (!strcmp(key, "k_in")) cfg.k_in = x;
            else if (!strcmp(key, "k_out")) cfg.k_out = x;
            else if (!strcmp(key, "k_leak")) cfg.k_leak = x;
            else if (!strcmp(key, "xdcr_fs")) cfg.fs = x;
            else if (!strcmp(key, "xdcr_min")) cfg.omin = x;
            else if (!strcmp(key, "xdcr_span")) cfg.ospan = x;
            else if (!strcmp(key, "vcc_mv")) cfg.vcc_mv = (int)x;
            else if (!strcmp(key, "byte_cycles")) cfg.byte_cycles = (uint64_t)x;
            else if (!strcmp(key, "log_p_us")) cfg.log_p_cyc = (uint64_t)(x * CYC_PER_US);
            else die("unknown setting", line);
            continue;
        }
        /* an event: <t_us> <kind> <rest> */
        {
            char *p = s, *rest;
            t_us = strtod(p, &p);
            while (isspace((unsigned char)*p)) p++;
            rest = p;
            while (*rest && !isspace((unsigned char)*rest)) rest++;
            if (rest - p >= (long)sizeof key) die("bad event", line);
            memcpy(key, p, (size_t)(rest - p));
            key[rest - p] = '\0';
            if (*rest) rest++;               /* one separator; the rest is verbatim */
            memset(&e, 0, sizeof e);
            e.cyc = (uint64_t)llround(t_us * CYC_PER_US);
            e.line = line;
            if (!strcmp(key, "adc")) {
                if (sscanf(rest, "%31s", arg) != 1) die("adc needs an argument", line);
                if (!strcmp(arg, "freeze")) e.kind = EV_ADC_FREEZE;
                else if (!strcmp(arg, "plant")) e.kind = EV_ADC_PLANT;
                else { e.kind = EV_ADC_MV; e.x = atof(arg); }
            } else if (!strcmp(key, "uart")) {
                e.kind = EV_UART;
                e.bytes = unescape(rest, &e.n, line);
            } else if (!strcmp(key, "uart_fe") || !strcmp(key, "uart_lost")) {
                e.kind = !strcmp(key, "uart_fe") ? EV_UART_FE : EV_UART_LOST;
                e.a = (unsigned)strtoul(rest, NULL, 16) & 0xffu;
            } else if (!strcmp(key, "hang")) {
                e.kind = EV_HANG;
                if (sscanf(rest, "%x %u", &e.a, &e.b) != 2) die("hang <pc hex> <0|1>", line);
            } else if (!strcmp(key, "plant_p")) {
                e.kind = EV_PLANT_P;
                e.x = atof(rest);
            } else if (!strcmp(key, "valve_in_stuck")) {
                e.kind = EV_VALVE_STUCK;
                e.x = atof(rest);
            } else if (!strcmp(key, "valve_out_stuck")) {
                e.kind = EV_VALVE_OUT_STUCK;
                e.x = atof(rest);
            } else {
                die("unknown event", line);
            }
            e.text = xstrdup(s);
            if (n_evs == cap) {
                cap = cap ? 2 * cap : 64;
                evs = realloc(evs, cap * sizeof *evs);
                if (!evs) die("out of memory", 0);
            }
            evs[n_evs++] = e;
        }
    }
    fclose(f);
    if (cfg.end_cyc == 0) {
        die("the script has no end_us", 0);
    }
    qsort(evs, n_evs, sizeof *evs, ev_cmp);
}

/* ------------------------------------------------------------------- main */

static void quiet_logger(avr_t *a, const int level, const char *fmt, va_list ap)
{
    (void)a;
    if (level <= LOG_ERROR || verbose) {
        fprintf(stderr, "simavr: ");
        vfprintf(stderr, fmt, ap);
    }
}

static void no_sleep(avr_t *a, avr_cycle_count_t how_long)
{
    (void)a;
    (void)how_long;                 /* run as fast as the host can, not in real time */
}

static avr_uart_t *find_uart0(void)
{
    for (avr_io_t *io = avr->io_port; io; io = io->next) {
        if (io->kind && !strcmp(io->kind, "uart") && ((avr_uart_t *)io)->name == '0') {
            return (avr_uart_t *)io;
        }
    }
    return NULL;
}

int main(int argc, char **argv)
{
    elf_firmware_t fw;
    uint32_t flags = 0;
    int state = cpu_Running, ai = 1;
    avr_flashaddr_t last_pc = 0;
    if (argc > 1 && !strcmp(argv[1], "-v")) {
        verbose = 1;
        ai++;
    }
    if (argc - ai != 2) {
        fprintf(stderr, "usage: faultbench_driver [-v] controller.elf script.txt\n");
        return 2;
    }
    read_script(argv[ai + 1]);
    avr_global_logger_set(quiet_logger);
    memset(&fw, 0, sizeof fw);
    if (elf_read_firmware(argv[ai], &fw) != 0) {
        die("cannot read the firmware ELF", 0);
    }
    avr = avr_make_mcu_by_name("atmega2560");
    if (!avr) {
        die("simavr has no atmega2560", 0);
    }
    avr_init(avr);
    fw.frequency = F_CPU;
    avr_load_firmware(avr, &fw);
    avr->frequency = F_CPU;
    avr->vcc = avr->avcc = avr->aref = (uint32_t)cfg.vcc_mv;
    avr->sleep = no_sleep;
    avr->log = LOG_WARNING;

    uart0 = find_uart0();
    if (!uart0) {
        die("no USART0 in simavr's atmega2560", 0);
    }
    avr_ioctl(avr, AVR_IOCTL_UART_SET_FLAGS('0'), &flags);   /* no stdio echo, no usleep */
    irq_rx = avr_io_getirq(avr, AVR_IOCTL_UART_GETIRQ('0'), UART_IRQ_INPUT);
    avr_irq_register_notify(avr_io_getirq(avr, AVR_IOCTL_UART_GETIRQ('0'), UART_IRQ_OUTPUT),
                            uart_out_hook, NULL);
    irq_adc0 = avr_io_getirq(avr, AVR_IOCTL_ADC_GETIRQ, ADC_IRQ_ADC0);
    avr_irq_register_notify(avr_io_getirq(avr, AVR_IOCTL_ADC_GETIRQ, ADC_IRQ_OUT_TRIGGER),
                            adc_trigger_hook, NULL);

    plant_p = plant_pmax = cfg.p0;
    plant_last_cyc = 0;
    sample_and_hold();
    printf("# faultbench %s: atmega2560 %u Hz, plant %d\n", argv[ai], F_CPU, cfg.plant);
    arm_bench_timer();
    while (avr->cycle < cfg.end_cyc) {
        state = avr_run(avr);
        if (state == cpu_Done || state == cpu_Crashed) {
            break;
        }
        if (avr->pc == 0 && last_pc != 0) {          /* reset (the watchdog): */
            printf("R %llu\n", (unsigned long long)avr->cycle);
            arm_bench_timer();                       /* simavr dropped every cycle timer */
        }
        last_pc = avr->pc;
        if (hang_pending) {
            unsigned op = (unsigned)avr->flash[hang_pc] | ((unsigned)avr->flash[hang_pc + 1] << 8);
            hang_pending = 0;
            if (op != 0xcfffu) {
                fprintf(stderr, "faultbench: hang: flash at 0x%x holds 0x%04x, not rjmp .\n",
                        hang_pc, op);
                return 2;
            }
            avr->pc = hang_pc;
            last_pc = hang_pc;
            if (!hang_irq) {
                avr->sreg[S_I] = 0;
            }
            if (avr->state == cpu_Sleeping) {
                avr->state = cpu_Running;
            }
        }
        valves_check();
        rxc_level();
        if (avr->flash[avr->pc] == 0xa8 && avr->flash[avr->pc + 1] == 0x95) {
            printf("K %llu\n", (unsigned long long)avr->cycle);      /* wdr */
        }
    }
    if (cfg.plant) {
        plant_advance();
    }
    printf("X %llu %d %.0f\n", (unsigned long long)avr->cycle, state, plant_pmax);
    return 0;
}
