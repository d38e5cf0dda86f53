/*
 * AVR (ATmega2560, 16 MHz, run in simavr) test harness for one generated q15 scene (docs/q15.md):
 * uint16_t code in, int16_t fields out. The inputs are ranges, not tables: every code of
 * [Q15_FIRST, Q15_LAST] through <name>_forward, then every raw dl of [Q15_IFIRST, Q15_ILAST]
 * through <name>_inverse (none if Q15_ILAST < Q15_IFIRST), so 65,536 inputs need no flash.
 *
 * Build (what mpam_codegen.targets.avr.q15 runs; flags: targets/avr/__init__.py):
 *   avr-gcc -mmcu=atmega2560 -Os -std=c99 ... -DSCENE=<name> -DSCENE_UC=<NAME> -I<gen dir> \
 *           -DQ15_FIRST=0 -DQ15_LAST=65535 -DQ15_IFIRST=1 -DQ15_ILAST=0 -c harness_q15.c
 *
 * Output on UART0 (one line per input, decimal integers):
 *   o <overhead_fwd> <overhead_inv> <isr_cycles>   calibration, printed first
 *   f <status> <stage> <raw field>... <cycles>     forward, one per code, fields in <NAME>_FIELD_LIST order
 *   i <status> <code> <cycles>                     inverse, one per raw dl
 *   s <below_main> <below_call>                    peak stack (harness_common.h)
 *   done
 * Timing as in harness.c: Timer1 at clk/1 around a call through a volatile pointer, the
 * empty call's cycles and the overflow interrupts subtracted.
 */
#include "harness_common.h"

#if !defined(SCENE) || !defined(SCENE_UC) || !defined(Q15_FIRST) || !defined(Q15_LAST)
#error "compile with -DSCENE=<name> -DSCENE_UC=<NAME> -DQ15_FIRST=<code> -DQ15_LAST=<code>"
#endif
#ifndef Q15_IFIRST
#define Q15_IFIRST 1
#define Q15_ILAST 0
#endif

#define H_CAT_(a, b) a##b
#define H_CAT(a, b) H_CAT_(a, b)
#define H_STR_(x) #x
#define H_STR(x) H_STR_(x)
#include H_STR(SCENE.h)

#define S_FORWARD     H_CAT(SCENE, _forward)
#define S_INVERSE     H_CAT(SCENE, _inverse)
#define S_OUT         H_CAT(SCENE, _state)
#define S_FIELD_LIST  H_CAT(SCENE_UC, _FIELD_LIST)
#define S_HAS_INVERSE H_CAT(SCENE_UC, _HAS_INVERSE)

typedef char harness_scene_must_be_q15[(H_CAT(SCENE_UC, _Q15) == 1) ? 1 : -1];

typedef int (*fwd_fn)(uint16_t, S_OUT *);
static int empty_forward(uint16_t c, S_OUT *out)
{
    (void)c;
    (void)out;
    return 0;
}
static fwd_fn volatile fwd_real_ptr = S_FORWARD;
static fwd_fn volatile fwd_empty_ptr = empty_forward;
static S_OUT fwd_out;

__attribute__((noinline, noclone))
static uint32_t time_forward(fwd_fn fn, uint16_t x, int *status)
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
typedef int (*inv_fn)(int16_t, uint16_t *);
static int empty_inverse(int16_t dl, uint16_t *c)
{
    (void)dl;
    (void)c;
    return 0;
}
static inv_fn volatile inv_real_ptr = S_INVERSE;
static inv_fn volatile inv_empty_ptr = empty_inverse;
static uint16_t inv_out;

__attribute__((noinline, noclone))
static uint32_t time_inverse(inv_fn fn, int16_t x, int *status)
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

#define FIELD_PRINT(f) put_int(fwd_out.f);

int main(void)
{
    uint16_t sp_main;
    uint32_t ovh_f = 0xffffffffu, ovh_i = 0u, isr_cost;
    uint32_t c;
    uint8_t k;
    int st;

    (void)put_real;            /* harness_common.h's float printer: no float here */
    cli();
    STACK_PAINT_BELOW(sp_main);
    uart_init();
    TIMSK1 = _BV(TOIE1);
    sei();

    for (k = 0; k < 4u; k++) {
        uint32_t t = time_forward(fwd_empty_ptr, 0u, &st);
        if (t < ovh_f) {
            ovh_f = t;
        }
    }
#if S_HAS_INVERSE
    ovh_i = 0xffffffffu;
    for (k = 0; k < 4u; k++) {
        uint32_t t = time_inverse(inv_empty_ptr, 0, &st);
        if (t < ovh_i) {
            ovh_i = t;
        }
    }
#endif
    isr_cost = isr_overflow_cost();
    calibration_report(ovh_f, ovh_i, isr_cost);

    for (c = (uint32_t)(Q15_FIRST); c <= (uint32_t)(Q15_LAST); c++) {
        uint32_t t = time_forward(fwd_real_ptr, (uint16_t)c, &st);
        t = sub_sat(t, ovh_f + isr_cost * last_ovf);
        uart_putc('f');
        put_int(st);
        put_u32(fwd_out.stage);
#define MPAM_FIELD FIELD_PRINT
        S_FIELD_LIST
#undef MPAM_FIELD
        put_u32(t);
        uart_putc('\n');
    }
#if S_HAS_INVERSE
    {
        int32_t d;
        for (d = (int32_t)(Q15_IFIRST); d <= (int32_t)(Q15_ILAST); d++) {
            uint32_t t = time_inverse(inv_real_ptr, (int16_t)d, &st);
            t = sub_sat(t, ovh_i + isr_cost * last_ovf);
            uart_putc('i');
            put_int(st);
            put_u32(inv_out);
            put_u32(t);
            uart_putc('\n');
        }
    }
#endif

    stack_report(sp_main);
    harness_finish();
}
