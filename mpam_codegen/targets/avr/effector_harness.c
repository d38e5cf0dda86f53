/*
 * AVR (ATmega2560, 16 MHz, run in simavr) test harness for one generated float
 * end-effector scene (docs/effector.md). The pattern of harness.c, for the effector's
 * contract: <name>_forward(const real p[3], <name>_tip *) and
 * <name>_inverse(const real tip[3], real p[3]).
 *
 * Build (see effector.mk):
 *   avr-gcc -mmcu=atmega2560 -Os -std=c99 ... -DSCENE=<name> -DSCENE_UC=<NAME> \
 *           -I<gen dir> -include <inputs.h> -c effector_harness.c
 *
 * inputs.h (written by mpam_codegen/effector_verify.py) defines
 *   HARNESS_N_INPUTS                                  number of inputs
 *   const uint8_t  harness_kinds[]      PROGMEM       0 = forward, 1 = inverse
 *   const uint32_t harness_inputs[][3]  PROGMEM       IEEE-754 bit patterns: p[3] or tip[3]
 *
 * Output on UART0 ('\n' terminated lines; floats as the 8 hex digits of their bit pattern):
 *   o <overhead_fwd> <overhead_inv> <isr_cycles>      calibration, printed first
 *   f <status> <x> <y> <z> [<J00> ... <J22>] <dl1> <dl2> <dl3> <cycles>
 *   i <status> <p1> <p2> <p3> <cycles>
 *   s <below_main> <below_call>                       peak stack (bytes), as in harness.c
 *   done
 * then cli(); sleep_cpu() (simavr exits).
 *
 * Timing: Timer1 at clk/1 plus an overflow counter; the call goes through a volatile
 * function pointer; the printed cycles are raw - overhead of an empty call with the same
 * signature - overflows * ISR cost.
 */
#include "harness_common.h"  /* UART0, Timer1, stack painting, the end of the run */

#if !defined(SCENE) || !defined(SCENE_UC)
#error "compile with -DSCENE=<name> -DSCENE_UC=<NAME>"
#endif

#define H_CAT_(a, b) a##b
#define H_CAT(a, b) H_CAT_(a, b)
#define H_STR_(x) #x
#define H_STR(x) H_STR_(x)

#include H_STR(SCENE.h)

#ifndef HARNESS_N_INPUTS
#error "inputs.h missing: pass -include <inputs.h>"
#endif

#define S_FORWARD      H_CAT(SCENE, _forward)
#define S_INVERSE      H_CAT(SCENE, _inverse)
#define S_TIP          H_CAT(SCENE, _tip)
#define S_REAL         H_CAT(SCENE, _real)
#define S_HAS_JACOBIAN H_CAT(SCENE_UC, _HAS_JACOBIAN)
#define S_HAS_INVERSE  H_CAT(SCENE_UC, _HAS_INVERSE)

typedef char harness_real_must_be_32_bit[(sizeof(S_REAL) == 4u) ? 1 : -1];

typedef int (*fwd_fn)(const S_REAL *, S_TIP *);
#if S_HAS_INVERSE
typedef int (*inv_fn)(const S_REAL *, S_REAL *);
#endif

static int empty_forward(const S_REAL *p, S_TIP *out)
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

static fwd_fn volatile fwd_real_ptr = S_FORWARD;
static fwd_fn volatile fwd_empty_ptr = empty_forward;
#if S_HAS_INVERSE
static inv_fn volatile inv_real_ptr = S_INVERSE;
static inv_fn volatile inv_empty_ptr = empty_inverse;
#endif

static S_TIP fwd_out;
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


int main(void)
{
    uint16_t i;
    uint16_t sp_main;
    uint32_t ovh_f, ovh_i = 0u, isr_cost;
    int st;
    uint8_t k;

    cli();
    STACK_PAINT_BELOW(sp_main);
    uart_init();
    TIMSK1 = _BV(TOIE1);
    sei();

    in3[0] = in3[1] = in3[2] = (S_REAL)0;
    ovh_f = 0xffffffffu;
    for (i = 0; i < 4u; i++) {
        uint32_t t = time_forward(fwd_empty_ptr, &st);
        if (t < ovh_f) {
            ovh_f = t;
        }
    }
#if S_HAS_INVERSE
    ovh_i = 0xffffffffu;
    for (i = 0; i < 4u; i++) {
        uint32_t t = time_inverse(inv_empty_ptr, &st);
        if (t < ovh_i) {
            ovh_i = t;
        }
    }
#endif
    isr_cost = isr_overflow_cost();
    calibration_report(ovh_f, ovh_i, isr_cost);

    for (i = 0; i < (uint16_t)HARNESS_N_INPUTS; i++) {
        uint8_t kind = pgm_read_byte(&harness_kinds[i]);
        uint32_t t;
        for (k = 0; k < 3u; k++) {
            uint32_t w = pgm_read_dword(&harness_inputs[i][k]);
            memcpy(&in3[k], &w, sizeof w);
        }
        if (kind == 0u) {
            t = time_forward(fwd_real_ptr, &st);
            t = sub_sat(t, ovh_f + isr_cost * last_ovf);
            uart_putc('f');
            put_int(st);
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
            put_u32(t);
            uart_putc('\n');
        } else {
#if S_HAS_INVERSE
            t = time_inverse(inv_real_ptr, &st);
            t = sub_sat(t, ovh_i + isr_cost * last_ovf);
            uart_putc('i');
            put_int(st);
            for (k = 0; k < 3u; k++) {
                put_real(inv_out[k]);
            }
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
