/*
 * AVR (ATmega2560, 16 MHz, run in simavr) test harness for one generated float scene:
 * a single actuator (docs/contract.md) or, compiled with -DHARNESS_EFFECTOR, an
 * end-effector of three (docs/effector.md: <name>_forward(const real p[3], <name>_tip *),
 * <name>_inverse(const real tip[3], real p[3])).
 *
 * Build (what mpam_codegen.targets.avr runs; flags: targets/avr/__init__.py):
 *   avr-gcc -mmcu=atmega2560 -Os -std=c99 ... [-DHARNESS_EFFECTOR] -DSCENE=<name> \
 *           -DSCENE_UC=<NAME> -I<gen dir> -include <inputs.h> -c harness.c
 *
 * inputs.h (written by mpam_codegen.targets.avr) must define
 *   HARNESS_N_INPUTS                               number of inputs
 *   const uint8_t  harness_kinds[]  PROGMEM        0 = forward, 1 = inverse
 *   const uint32_t harness_inputs[] PROGMEM        IEEE-754 bit patterns of the inputs
 *                                                  (effector: harness_inputs[][3], p[3] or tip[3])
 *
 * Output on UART0 (one line per input, '\n' terminated; floats are the 8 lowercase
 * hex digits of their IEEE-754 bit pattern, integers are decimal):
 *   o <overhead_fwd> <overhead_inv> <isr_cycles>   calibration, printed first
 *   f <status> <stage> <hex32 field>... <cycles>   forward, fields in <NAME>_FIELD_LIST order
 *   i <status> <hex32 p_i> <cycles>                inverse
 * effector:
 *   f <status> <x> <y> <z> [<J00> ... <J22>] <dl1> <dl2> <dl3> <cycles>
 *   i <status> <p1> <p2> <p3> <cycles>
 * both:
 *   s <below_main> <below_call>                    peak stack over the run, bytes below
 *                                                  main()'s SP and below the SP at the
 *                                                  timed call (the latter = the model's
 *                                                  use incl. its return address, libm/
 *                                                  libgcc and possibly one Timer1 ISR
 *                                                  frame of 8 bytes)
 *   done
 * then cli(); sleep_cpu() (simavr exits on sleep with interrupts off).
 *
 * Timing: Timer1 at clk/1 plus an overflow counter (TIMER1_OVF ISR). The call is made
 * through a volatile function pointer so that the timed code is identical for the real
 * function and for the empty calibration function; the cycles printed are
 * raw - overhead - overflows * isr_cycles, i.e. the cost of the function body (call/ret,
 * argument set-up and the harness's own overflow interrupts removed).
 */
#include "harness_common.h"  /* UART0, Timer1, stack painting, the end of the run */

#if !defined(SCENE) || !defined(SCENE_UC)
#error "compile with -DSCENE=<name> -DSCENE_UC=<NAME>"
#endif

#define H_CAT_(a, b) a##b
#define H_CAT(a, b) H_CAT_(a, b)
#define H_STR_(x) #x
#define H_STR(x) H_STR_(x)

#ifdef SCENE_HEADER
#include SCENE_HEADER
#else
#include H_STR(SCENE.h)
#endif

#ifndef HARNESS_N_INPUTS
#error "inputs.h missing: pass -include <inputs.h>"
#endif

#define S_FORWARD     H_CAT(SCENE, _forward)
#define S_INVERSE     H_CAT(SCENE, _inverse)
#define S_REAL        H_CAT(SCENE, _real)
#define S_HAS_INVERSE H_CAT(SCENE_UC, _HAS_INVERSE)
#ifndef HARNESS_EFFECTOR
#define S_OUT         H_CAT(SCENE, _state)
#define S_FIELD_LIST  H_CAT(SCENE_UC, _FIELD_LIST)
#else
#define S_OUT         H_CAT(SCENE, _tip)
#define S_HAS_JACOBIAN H_CAT(SCENE_UC, _HAS_JACOBIAN)
#endif

/* Only 32-bit reals are supported (float scenes). */
typedef char harness_real_must_be_32_bit[(sizeof(S_REAL) == 4u) ? 1 : -1];

#ifndef HARNESS_EFFECTOR
/* ------------------------------------------------------------- actuator: one input */
typedef int (*fwd_fn)(S_REAL, S_OUT *);
#if S_HAS_INVERSE
typedef int (*inv_fn)(S_REAL, S_REAL *);
#endif

/* Calibration targets: same signatures, empty bodies. */
static int empty_forward(S_REAL p, S_OUT *out)
{
    (void)p;
    (void)out;
    return 0;
}

#if S_HAS_INVERSE
static int empty_inverse(S_REAL dl, S_REAL *p)
{
    (void)dl;
    (void)p;
    return 0;
}
#endif

#else
/* --------------------------------------------------------- effector: three inputs */
typedef int (*fwd_fn)(const S_REAL *, S_OUT *);
#if S_HAS_INVERSE
typedef int (*inv_fn)(const S_REAL *, S_REAL *);
#endif

static int empty_forward(const S_REAL *p, S_OUT *out)
{
    (void)p;
    (void)out;
    return 0;
}

#if S_HAS_INVERSE
static int empty_inverse(const S_REAL *t, S_REAL *p)
{
    (void)t;
    (void)p;
    return 0;
}
#endif
#endif

/* Volatile pointers: the compiler cannot inline or specialise the timed calls. */
static fwd_fn volatile fwd_real_ptr = S_FORWARD;
static fwd_fn volatile fwd_empty_ptr = empty_forward;
#if S_HAS_INVERSE
static inv_fn volatile inv_real_ptr = S_INVERSE;
static inv_fn volatile inv_empty_ptr = empty_inverse;
#endif

static S_OUT fwd_out;

#ifndef HARNESS_EFFECTOR
#if S_HAS_INVERSE
static S_REAL inv_out;
#endif

__attribute__((noinline, noclone))
static uint32_t time_forward(fwd_fn fn, S_REAL x, int *status)
{
    uint32_t t;
    int st;
    sp_call = SP;
    TIMER_START();
    st = fn(x, &fwd_out);
    TIMER_STOP(t);
    *status = st;
    return t;
}

#if S_HAS_INVERSE
__attribute__((noinline, noclone))
static uint32_t time_inverse(inv_fn fn, S_REAL x, int *status)
{
    uint32_t t;
    int st;
    sp_call = SP;
    TIMER_START();
    st = fn(x, &inv_out);
    TIMER_STOP(t);
    *status = st;
    return t;
}
#endif

#define FIELD_PRINT(f) put_real(fwd_out.f);
#define TIME_FORWARD(fn) time_forward(fn, x, &st)
#define TIME_INVERSE(fn) time_inverse(fn, x, &st)
#define CALIBRATION_INPUT (S_REAL)0, &st

#else
static S_REAL in3[3];
#if S_HAS_INVERSE
static S_REAL inv_out[3];
#endif

__attribute__((noinline, noclone))
static uint32_t time_forward(fwd_fn fn, int *status)
{
    uint32_t t;
    int st;
    sp_call = SP;
    TIMER_START();
    st = fn(in3, &fwd_out);
    TIMER_STOP(t);
    *status = st;
    return t;
}

#if S_HAS_INVERSE
__attribute__((noinline, noclone))
static uint32_t time_inverse(inv_fn fn, int *status)
{
    uint32_t t;
    int st;
    sp_call = SP;
    TIMER_START();
    st = fn(in3, inv_out);
    TIMER_STOP(t);
    *status = st;
    return t;
}
#endif

#define TIME_FORWARD(fn) time_forward(fn, &st)
#define TIME_INVERSE(fn) time_inverse(fn, &st)
#define CALIBRATION_INPUT &st
#endif


int main(void)
{
    uint16_t i;
    uint16_t sp_main;
    uint32_t ovh_f, ovh_i = 0u, isr_cost;
    int st;
#ifdef HARNESS_EFFECTOR
    uint8_t k;
#endif

    cli();
    STACK_PAINT_BELOW(sp_main);
    uart_init();
    TIMSK1 = _BV(TOIE1);
    sei();

    /* Calibrate: the minimum of a few empty timed calls (deterministic on simavr). */
#ifdef HARNESS_EFFECTOR
    in3[0] = in3[1] = in3[2] = (S_REAL)0;
#endif
    ovh_f = 0xffffffffu;
    for (i = 0; i < 4u; i++) {
        uint32_t t = time_forward(fwd_empty_ptr, CALIBRATION_INPUT);
        if (t < ovh_f) {
            ovh_f = t;
        }
    }
#if S_HAS_INVERSE
    ovh_i = 0xffffffffu;
    for (i = 0; i < 4u; i++) {
        uint32_t t = time_inverse(inv_empty_ptr, CALIBRATION_INPUT);
        if (t < ovh_i) {
            ovh_i = t;
        }
    }
#endif
    isr_cost = isr_overflow_cost();
    calibration_report(ovh_f, ovh_i, isr_cost);

    for (i = 0; i < (uint16_t)HARNESS_N_INPUTS; i++) {
        uint8_t kind = pgm_read_byte(&harness_kinds[i]);
#ifndef HARNESS_EFFECTOR
        uint32_t w = pgm_read_dword(&harness_inputs[i]);
        S_REAL x;
        uint32_t t;
        memcpy(&x, &w, sizeof x);
#else
        uint32_t t;
        for (k = 0; k < 3u; k++) {
            uint32_t w = pgm_read_dword(&harness_inputs[i][k]);
            memcpy(&in3[k], &w, sizeof w);
        }
#endif
        if (kind == 0u) {
            t = TIME_FORWARD(fwd_real_ptr);
            t = sub_sat(t, ovh_f + isr_cost * last_ovf);
            uart_putc('f');
            put_int(st);
#ifndef HARNESS_EFFECTOR
            put_u32(fwd_out.stage);
#define MPAM_FIELD FIELD_PRINT
            S_FIELD_LIST
#undef MPAM_FIELD
#else
            put_real(fwd_out.x);
            put_real(fwd_out.y);
            put_real(fwd_out.z);
#if S_HAS_JACOBIAN
            {
                uint8_t r, c;
                for (r = 0; r < 3u; r++) {
                    for (c = 0; c < 3u; c++) {
                        put_real(fwd_out.J[r][c]);
                    }
                }
            }
#endif
            for (k = 0; k < 3u; k++) {
                put_real(fwd_out.dl[k]);
            }
#endif
            put_u32(t);
            uart_putc('\n');
        } else {
#if S_HAS_INVERSE
            t = TIME_INVERSE(inv_real_ptr);
            t = sub_sat(t, ovh_i + isr_cost * last_ovf);
            uart_putc('i');
            put_int(st);
#ifndef HARNESS_EFFECTOR
            put_real(inv_out);
#else
            for (k = 0; k < 3u; k++) {
                put_real(inv_out[k]);
            }
#endif
            put_u32(t);
            uart_putc('\n');
#else
            uart_puts_P(PSTR("e inverse not available\n"));
#endif
        }
    }

    stack_report(sp_main);
    harness_finish();
}
