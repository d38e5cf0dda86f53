/*
 * AVR (ATmega2560, 16 MHz) test harness for one generated float scene.
 *
 * Build (see Makefile):
 *   avr-gcc -mmcu=atmega2560 -Os -std=c99 ... -DSCENE=<name> -DSCENE_UC=<NAME> \
 *           -I<gen dir> -include <inputs.h> -c harness.c
 *
 * inputs.h (written by mpam_codegen/verify_avr.py) must define
 *   HARNESS_N_INPUTS                               number of inputs
 *   const uint8_t  harness_kinds[]  PROGMEM        0 = forward, 1 = inverse
 *   const uint32_t harness_inputs[] PROGMEM        IEEE-754 bit patterns of the inputs
 *
 * Output on UART0 (one line per input, '\n' terminated; floats are the 8 lowercase
 * hex digits of their IEEE-754 bit pattern, integers are decimal):
 *   o <overhead_fwd> <overhead_inv> <isr_cycles>   calibration, printed first
 *   f <status> <stage> <hex32 field>... <cycles>   forward, fields in <NAME>_FIELDS order
 *   i <status> <hex32 p_i> <cycles>                inverse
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
#define S_STATE       H_CAT(SCENE, _state)
#define S_REAL        H_CAT(SCENE, _real)
#define S_FIELDS      H_CAT(SCENE_UC, _FIELDS)
#define S_HAS_INVERSE H_CAT(SCENE_UC, _HAS_INVERSE)

/* Only 32-bit reals are supported (float scenes). */
typedef char harness_real_must_be_32_bit[(sizeof(S_REAL) == 4u) ? 1 : -1];

typedef int (*fwd_fn)(S_REAL, S_STATE *);
#if S_HAS_INVERSE
typedef int (*inv_fn)(S_REAL, S_REAL *);
#endif

/* Calibration targets: same signatures, empty bodies. */
static int empty_forward(S_REAL p, S_STATE *out)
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

/* Volatile pointers: the compiler cannot inline or specialise the timed calls. */
static fwd_fn volatile fwd_real_ptr = S_FORWARD;
static fwd_fn volatile fwd_empty_ptr = empty_forward;
#if S_HAS_INVERSE
static inv_fn volatile inv_real_ptr = S_INVERSE;
static inv_fn volatile inv_empty_ptr = empty_inverse;
#endif

static S_STATE fwd_out;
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

int main(void)
{
    uint16_t i;
    uint16_t sp_main;
    uint32_t ovh_f, ovh_i = 0u, isr_cost;
    int st;

    cli();
    STACK_PAINT_BELOW(sp_main);

    uart_init();
    TIMSK1 = _BV(TOIE1);
    sei();

    /* Calibrate: the minimum of a few empty timed calls (deterministic on simavr). */
    ovh_f = 0xffffffffu;
    for (i = 0; i < 4u; i++) {
        uint32_t t = time_forward(fwd_empty_ptr, (S_REAL)0, &st);
        if (t < ovh_f) {
            ovh_f = t;
        }
    }
#if S_HAS_INVERSE
    ovh_i = 0xffffffffu;
    for (i = 0; i < 4u; i++) {
        uint32_t t = time_inverse(inv_empty_ptr, (S_REAL)0, &st);
        if (t < ovh_i) {
            ovh_i = t;
        }
    }
#endif
    isr_cost = isr_overflow_cost();
    calibration_report(ovh_f, ovh_i, isr_cost);

    for (i = 0; i < (uint16_t)HARNESS_N_INPUTS; i++) {
        uint8_t kind = pgm_read_byte(&harness_kinds[i]);
        uint32_t w = pgm_read_dword(&harness_inputs[i]);
        S_REAL x;
        uint32_t t;
        memcpy(&x, &w, sizeof x);
        if (kind == 0u) {
            t = time_forward(fwd_real_ptr, x, &st);
            t = sub_sat(t, ovh_f + isr_cost * last_ovf);
            uart_putc('f');
            put_int(st);
            put_u32(fwd_out.stage);
            S_FIELDS(FIELD_PRINT)
            put_u32(t);
            uart_putc('\n');
        } else {
#if S_HAS_INVERSE
            t = time_inverse(inv_real_ptr, x, &st);
            t = sub_sat(t, ovh_i + isr_cost * last_ovf);
            uart_putc('i');
            put_int(st);
            put_real(inv_out);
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
