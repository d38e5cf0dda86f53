/*
 * effector_controller.c: firmware for the three-MPAM end-effector (the seed paper's catheter tip) on an
 * Arduino Mega 2560 (ATmega2560, 16 MHz). docs/effector_controller.md.
 *
 *   A0, A1, A2  <- the three MPAMs' ratiometric pressure transducers
 *   D6, D7, D8  -> OC4A, OC4B, OC4C: PWM to the drivers of the three INFLATE valves
 *   D5, D2, D3  -> OC3A, OC3B, OC3C: PWM to the drivers of the three BLEED valves
 *   D0/D1 UART0: tip setpoints in (x y z in um), telemetry out
 *
 * Every 1 ms (Timer1) the tick interrupt reads the three pressures (converted by a chain of
 * ADC conversions started one tick earlier), checks each of them as the single-MPAM firmware
 * does (sensor window, over-pressure, the rise while inflating) in every state, and runs the
 * three PI loops on pressure. A fault on any channel latches and puts every channel in the safe
 * state (inflate closed, bleed fully open): the catheter relaxes straight, as it does from
 * every pose. The main loop turns a tip setpoint into three pressure setpoints with the
 * generated effector inverse (<scene>_inverse, at most every INVERSE_DIV ticks: 100 Hz), runs
 * the forward map on the measured pressures for the tip estimate of the telemetry, parses
 * commands, reports faults, sends telemetry, and resets the watchdog while ticks advance.
 *
 * -DPLANT_SIM: three first-order pneumatic plants integrated in the tick in place of the ADC,
 * a script of setpoints (and optional faults) fed through the receive path; the run ends with
 * cli(); sleep_cpu() (simavr exits). Output lines never contain '.'.
 */
#include <stdint.h>
#include <string.h>
#include <avr/io.h>
#include <avr/interrupt.h>
#include <avr/pgmspace.h>
#include <avr/sleep.h>
#include <avr/wdt.h>

#include "config.h"

#define BAUD UART_BAUD
#define BAUD_TOL UART_BAUD_TOL
#include <util/setbaud.h>

#define LINE_BYTES 180
#include "../common/serial.h"

/* ------------------------------------------------------------------ the scene */

#ifndef SCENE
#define SCENE eff3
#endif
#ifndef SCENE_UC
#define SCENE_UC EFF3
#endif
#define C_CAT_(a, b) a##b
#define C_CAT(a, b) C_CAT_(a, b)
#define C_STR_(x) #x
#define C_STR(x) C_STR_(x)
#include C_STR(SCENE.h)

#define S_FORWARD     C_CAT(SCENE, _forward)
#define S_INVERSE     C_CAT(SCENE, _inverse)
#define S_TIP         C_CAT(SCENE, _tip)
#define S_REAL        C_CAT(SCENE, _real)
#define S_P_MIN       C_CAT(SCENE_UC, _P_MIN)
#define S_P_MAX       C_CAT(SCENE_UC, _P_MAX)
#define S_HAS_INVERSE C_CAT(SCENE_UC, _HAS_INVERSE)
#define S_UNREACHABLE C_CAT(SCENE_UC, _UNREACHABLE)
#if !S_HAS_INVERSE
#error "the effector controller needs a scene with inverse = true"
#endif
typedef char scene_real_must_be_float[(sizeof(S_REAL) == sizeof(float)) ? 1 : -1];

/* --------------------------------------------------------- derived constants */

#define NCH 3u
#define TICK_COUNTS (F_CPU / CTRL_LOOP_HZ)
#if TICK_COUNTS > 65536UL || TICK_COUNTS < 2000UL
#error "CTRL_LOOP_HZ out of range"
#endif
#define TICK_S (1.0f / (float)CTRL_LOOP_HZ)
#if CONTROLLER_WATCHDOG < -1 || CONTROLLER_WATCHDOG > 9
#error "CONTROLLER_WATCHDOG must be an avr/wdt.h WDTO_ constant (0..9) or -1 (off)"
#endif
#define ADC_GAIN   (XDCR_P_FS / (XDCR_OUT_SPAN * ADC_COUNTS))
#define ADC_OFFSET ((ADC_CODE_OFFSET / ADC_COUNTS - XDCR_OUT_MIN) / XDCR_OUT_SPAN * XDCR_P_FS)
#define PL_TICKS ((uint16_t)((PLAUS_WINDOW_MS * CTRL_LOOP_HZ + 500UL) / 1000UL))
#if PLAUS_WINDOW_MS < 2 || (PLAUS_WINDOW_MS * CTRL_LOOP_HZ) / 1000UL > 200UL
#error "PLAUS_WINDOW_MS out of range (2 ms .. 200 ticks)"
#endif
#define PL_HI_MIN ((uint16_t)(PLAUS_DUTY * (float)(PWM_TOP + 1UL) + 0.5f))
#define PL_RISE_CODES ((int16_t)(PLAUS_MIN_RISE / ADC_GAIN + 0.999f))
#define RX_TIMEOUT_TICKS ((uint32_t)((RX_LINE_TIMEOUT_MS * CTRL_LOOP_HZ + 999UL) / 1000UL))
#define HI_FULL ((uint16_t)(PWM_TOP + 1UL))

/* flags (telemetry) */
#define F_SENSOR   0x01u
#define F_OVERP    0x02u
#define F_OFF      0x04u
#define F_CLAMPED  0x08u   /* the tip setpoint was unreachable: the nearest reachable tip is used */
#define F_SAT      0x10u
#define F_MODEL    0x20u   /* the forward map's input was outside [P_MIN, P_MAX] */
#define F_FAULT    0x40u

/* latched faults, per channel (as the single-MPAM firmware's bits) */
#define FAULT_SENSOR_LO 0x01u
#define FAULT_SENSOR_HI 0x02u
#define FAULT_OVERP     0x04u
#define FAULT_NO_RISE   0x08u
#define FAULT_WDT       0x10u
#define FAULT_BOR       0x20u

#define E_FRAMING   1u
#define E_OVERRUN   2u
#define E_BYTE      3u
#define E_LONG      4u
#define E_TIMEOUT   5u
#define E_NUMBER    6u
#define E_COMMAND   7u
#define E_CHECKSUM  8u
#define E_NOCHECK   9u
#define E_FAULT    10u
#define E_ACTIVE   11u

/* ------------------------------------------------------------- boot (.init3) */

static uint8_t boot_mcusr __attribute__((section(".noinit")));

/* First code after reset: the three inflate valves closed (PH3..PH5 low), the three bleed
 * valves (PE3..PE5) closed, or open after a watchdog or brown-out reset (or BOOT_BLEED_OPEN);
 * the reset cause saved; the watchdog started. */
void boot_safe(void) __attribute__((used, noinline));
void boot_safe(void)
{
    uint8_t m = MCUSR;
    uint8_t vent = (uint8_t)(BOOT_BLEED_OPEN || (m & (_BV(WDRF) | _BV(BORF))));
    const uint8_t bleed = _BV(PE3) | _BV(PE4) | _BV(PE5);
    PORTH = (uint8_t)(PORTH & (uint8_t)~(_BV(PH3) | _BV(PH4) | _BV(PH5)));
    DDRH |= _BV(PH3) | _BV(PH4) | _BV(PH5);
    PORTE = (uint8_t)((PORTE & (uint8_t)~bleed) | (vent ? bleed : 0u));
    DDRE |= bleed;
    MCUSR = 0;
    boot_mcusr = m;
#if CONTROLLER_WATCHDOG >= 0
    wdt_enable(CONTROLLER_WATCHDOG);
#else
    wdt_disable();
#endif
}
__asm__(".section .init3,\"ax\",@progbits\n\tcall boot_safe\n\t.text\n");

/* --------------------------------------------------- state shared with the ISR */

static volatile float p_set[NCH];        /* Pa (main loop writes with interrupts off) */
static volatile uint8_t ctrl_on;
static volatile uint8_t off_vent = BOOT_BLEED_OPEN;

static volatile uint32_t tick_count;
static volatile float p_meas[NCH];
static volatile uint16_t ocr_in[NCH], ocr_out[NCH];
static volatile uint8_t ctrl_flags;
static volatile uint16_t cyc_ctrl, cyc_ctrl_max;
static volatile uint32_t isr_cyc_sum;
static volatile uint16_t isr_cyc_max;

static volatile uint8_t fault_latched[NCH];
static volatile uint8_t fault_cond[NCH];
static volatile uint32_t fault_tick;
static volatile uint8_t fault_new;       /* channels with bits not yet reported */
static volatile uint16_t fault_adc[NCH];
static volatile float fault_p[NCH];

static float integ[NCH];
static uint16_t pl_hist[NCH][PL_TICKS];
static uint8_t pl_idx, pl_n[NCH];
static uint16_t cyc_work_ovh;

typedef struct {
    uint32_t t0, isr0;
} work_t;

__attribute__((noinline))
static void work_start(work_t *w)
{
    cli();
    w->t0 = cycles_locked();
    w->isr0 = isr_cyc_sum;
    sei();
}

/* Cycles of main-loop work minus the tick interrupts that hit it (32 bits: the inverse may take
 * more than 65,535). */
__attribute__((noinline))
static uint32_t work_cycles(const work_t *w)
{
    uint32_t d, isr;
    cli();
    d = cycles_locked() - w->t0;
    isr = isr_cyc_sum - w->isr0;
    sei();
    isr += cyc_work_ovh;
    return d > isr ? d - isr : 0u;
}

static uint8_t any_fault(void)
{
    return (uint8_t)(fault_latched[0] | fault_latched[1] | fault_latched[2]);
}

/* ------------------------------------------------------------------- valves */

static uint16_t duty_to_high(float d)
{
    uint16_t n = (uint16_t)(d * (float)(PWM_TOP + 1UL) + 0.5f);
    return n > HI_FULL ? HI_FULL : n;
}

/* Channel c's inflate valve (Timer4 OC4A/B/C on PH3/4/5) and bleed valve (Timer3 OC3A/B/C on
 * PE3/4/5): 0 and 100 % drive the pin from its port, as the single-MPAM firmware does. */
static void valve_in_write(uint8_t c, uint16_t hi)
{
    uint8_t pin = (uint8_t)_BV(PH3 + c), com = (uint8_t)_BV(COM4A1 - 2u * c);
    if (hi == 0u) {
        PORTH &= (uint8_t)~pin;
        TCCR4A &= (uint8_t)~com;
    } else if (hi >= HI_FULL) {
        PORTH |= pin;
        TCCR4A &= (uint8_t)~com;
    } else {
        if (c == 0u)
            OCR4A = hi - 1u;
        else if (c == 1u)
            OCR4B = hi - 1u;
        else
            OCR4C = hi - 1u;
        TCCR4A |= com;
    }
}

static void valve_out_write(uint8_t c, uint16_t hi)
{
    uint8_t pin = (uint8_t)_BV(PE3 + c), com = (uint8_t)_BV(COM3A1 - 2u * c);
    if (hi == 0u) {
        PORTE &= (uint8_t)~pin;
        TCCR3A &= (uint8_t)~com;
    } else if (hi >= HI_FULL) {
        PORTE |= pin;
        TCCR3A &= (uint8_t)~com;
    } else {
        if (c == 0u)
            OCR3A = hi - 1u;
        else if (c == 1u)
            OCR3B = hi - 1u;
        else
            OCR3C = hi - 1u;
        TCCR3A |= com;
    }
}

/* The valve that closes is written first: never both open on a channel. */
static void valves_write(uint8_t c, uint16_t hi_in, uint16_t hi_out)
{
    hi_in = hi_in > HI_FULL ? HI_FULL : hi_in;
    hi_out = hi_out > HI_FULL ? HI_FULL : hi_out;
    if (hi_in == 0u) {
        valve_in_write(c, 0);
        valve_out_write(c, hi_out);
    } else {
        valve_out_write(c, hi_out);
        valve_in_write(c, hi_in);
    }
    ocr_in[c] = hi_in;
    ocr_out[c] = hi_out;
}

static void pwm_init(void)
{
    TCCR4A = _BV(WGM41);
    TCCR4B = _BV(WGM43) | _BV(WGM42);
    ICR4 = PWM_TOP;
    TCCR3A = _BV(WGM31);
    TCCR3B = _BV(WGM33) | _BV(WGM32);
    ICR3 = PWM_TOP;
    OCR4A = OCR4B = OCR4C = 0;
    OCR3A = OCR3B = OCR3C = 0;
    TCCR4B = _BV(WGM43) | _BV(WGM42) | _BV(CS40);
    TCCR3B = _BV(WGM33) | _BV(WGM32) | _BV(CS30);
}

/* ---------------------------------------------------------- pressure input */

static volatile uint16_t adc_res[NCH];
static volatile uint8_t adc_ch;

#ifdef PLANT_SIM
static float plant_p[NCH];
static uint16_t plant_adc[NCH];
static uint8_t sim_force[NCH];           /* 0 none, 1 forced code, 2 frozen */
static uint16_t sim_code[NCH];

/* Duty the pin really outputs: (OCR + 1) / (TOP + 1) when connected to the timer, else the port bit. */
static float pin_duty(uint8_t connected, uint8_t high, uint16_t ocr)
{
    if (!connected)
        return high ? 1.0f : 0.0f;
    return (float)(ocr + 1u) * (1.0f / (float)(PWM_TOP + 1UL));
}

/* dp/dt = (K_IN d_in (P_SUPPLY - p) - K_OUT d_out p - K_LEAK p) / TAU, explicit Euler; the terms of a
 * closed valve skipped (the three plants cost the tick about 3,000 cycles: they are not the loop's) */
static void plant_step(void)
{
    uint8_t c;
    for (c = 0; c < NCH; c++) {
        uint8_t com_in = (uint8_t)_BV(COM4A1 - 2u * c), com_out = (uint8_t)_BV(COM3A1 - 2u * c);
        uint16_t oi = c == 0u ? OCR4A : (c == 1u ? OCR4B : OCR4C);
        uint16_t oo = c == 0u ? OCR3A : (c == 1u ? OCR3B : OCR3C);
        float d_in = pin_duty((uint8_t)(TCCR4A & com_in), (uint8_t)(PORTH & _BV(PH3 + c)), oi);
        float d_out = pin_duty((uint8_t)(TCCR3A & com_out), (uint8_t)(PORTE & _BV(PE3 + c)), oo);
        float p = plant_p[c] * (1.0f - PLANT_K_LEAK * TICK_S / PLANT_TAU);
        if (d_in > 0.0f)
            p += (PLANT_K_IN * TICK_S / PLANT_TAU) * d_in * (PLANT_P_SUPPLY - plant_p[c]);
        if (d_out > 0.0f)
            p -= (PLANT_K_OUT * TICK_S / PLANT_TAU) * d_out * plant_p[c];
        plant_p[c] = p < 0.0f ? 0.0f : p;
    }
}

/* The code the ATmega2560's ADC gives for the transducer at pressure p: floor(1024 Vout / Vsupply). */
static uint16_t plant_adc_code(float p)
{
    float v = (XDCR_OUT_MIN * 1024.0f) + (XDCR_OUT_SPAN * 1024.0f / XDCR_P_FS) * p;
    if (!(v > 0.0f))
        return 0;
    if (v >= 1023.0f)
        return 1023;
    return (uint16_t)v;
}

typedef struct {
    uint16_t ms;
    uint8_t ch, kind;
    int32_t value;
} sim_fault_t;
static const sim_fault_t sim_faults[] PROGMEM = {SIM_FAULTS};
static uint8_t sim_fnext;

/* the scripted faults, applied in the tick at their ms (before the plant's sample) */
static void sim_fault_step(uint32_t tick)
{
    while (sim_fnext < sizeof sim_faults / sizeof sim_faults[0]) {
        uint8_t ch = pgm_read_byte(&sim_faults[sim_fnext].ch);
        uint8_t kind = pgm_read_byte(&sim_faults[sim_fnext].kind);
        int32_t value = (int32_t)pgm_read_dword(&sim_faults[sim_fnext].value);
        if (ch >= NCH || tick < pgm_read_word(&sim_faults[sim_fnext].ms))
            break;
        if (kind == 1u) {
            sim_force[ch] = 1;
            sim_code[ch] = (uint16_t)value;
        } else if (kind == 2u) {
            sim_force[ch] = 2;
            sim_code[ch] = plant_adc[ch];
        } else if (kind == 3u) {
            plant_p[ch] = (float)value;
        } else {
            sim_force[ch] = 0;
        }
        sim_fnext++;
    }
}

static void plant_sample(void)
{
    uint8_t c;
    for (c = 0; c < NCH; c++) {
        uint16_t code = plant_adc_code(plant_p[c]);
        if (sim_force[c])
            code = sim_code[c];
        plant_adc[c] = code;
    }
}
#else
/* The chain of three conversions: the tick starts A0; each conversion's interrupt stores its
 * result and starts the next channel (3 x 104 us at 125 kHz, well inside the tick). */
ISR(ADC_vect)
{
    uint8_t c = adc_ch;
    adc_res[c] = ADC;
    if (++c < NCH) {
        adc_ch = c;
        ADMUX = (uint8_t)(_BV(REFS0) | c);
        ADCSRA |= _BV(ADSC);
    }
}
#endif

static void adc_init(void)
{
#ifndef PLANT_SIM
    DIDR0 = _BV(ADC0D) | _BV(ADC1D) | _BV(ADC2D);
    ADCSRB = 0;
    ADMUX = _BV(REFS0);
    ADCSRA = _BV(ADEN) | _BV(ADPS2) | _BV(ADPS1) | _BV(ADPS0);
    ADCSRA |= _BV(ADSC);                 /* a first conversion, discarded */
    while (ADCSRA & _BV(ADSC)) {
    }
    ADCSRA |= _BV(ADIE);
    adc_ch = 0;
    ADCSRA |= _BV(ADSC);                 /* the chain the first tick reads */
#else
    plant_sample();
#endif
}

/* ------------------------------------------------------------- control tick */

/* Safety first, on every channel, in every state; a fault on any channel holds all of them in
 * the safe state. Then off (hold, all closed) or the three PI loops. */
static void control_step(const uint16_t raw[NCH])
{
    uint8_t f = (uint8_t)(ctrl_flags & F_CLAMPED), c, latched_any = 0;
    float p[NCH];
    uint16_t old;
    for (c = 0; c < NCH; c++) {
        uint8_t cond = 0, latched;
        uint16_t r = raw[c];
        p[c] = (float)r * ADC_GAIN + ADC_OFFSET;
        if (r < ADC_FAULT_LO) {
            cond = FAULT_SENSOR_LO;
            f |= F_SENSOR;
        } else if (r > ADC_FAULT_HI) {
            cond = FAULT_SENSOR_HI;
            f |= F_SENSOR;
        }
        if (p[c] > P_LIMIT) {
            cond |= FAULT_OVERP;
            f |= F_OVERP;
        }
        old = pl_hist[c][pl_idx];
        pl_hist[c][pl_idx] = r;
        if (ocr_in[c] >= PL_HI_MIN) {
            if (pl_n[c] <= PL_TICKS)
                pl_n[c]++;
            if (pl_n[c] > PL_TICKS && (int16_t)(r - old) < PL_RISE_CODES)
                cond |= FAULT_NO_RISE;
        } else {
            pl_n[c] = 0;
        }
        latched = fault_latched[c];
        if (cond & (uint8_t)~latched) {
            latched |= cond;
            fault_latched[c] = latched;
            fault_tick = tick_count;
            fault_adc[c] = r;
            fault_p[c] = p[c];
            fault_new |= (uint8_t)(1u << c);
        }
        fault_cond[c] = cond;
        latched_any |= latched;
        p_meas[c] = p[c];
    }
    if (++pl_idx >= PL_TICKS)
        pl_idx = 0;
    for (c = 0; c < NCH; c++) {
        if (latched_any) {
            integ[c] = 0.0f;
            valves_write(c, 0, HI_FULL);
        } else if (!ctrl_on) {
            integ[c] = 0.0f;
            valves_write(c, 0, off_vent ? HI_FULL : 0u);
        } else {
            float e = p_set[c] - p[c];
            float up = PI_KP * e;
            float v = up + integ[c];
            float u;
            if (__builtin_fabsf(e) < PI_I_BAND && !((v >= 1.0f && e > 0.0f) || (v <= -1.0f && e < 0.0f))) {
                integ[c] += (PI_KI * TICK_S) * e;
                if (integ[c] > PI_I_MAX)
                    integ[c] = PI_I_MAX;
                else if (integ[c] < -PI_I_MAX)
                    integ[c] = -PI_I_MAX;
            }
            u = up + integ[c];
            if (u > 1.0f) {
                u = 1.0f;
                f |= F_SAT;
            } else if (u < -1.0f) {
                u = -1.0f;
                f |= F_SAT;
            }
            if (u > 0.0f)
                valves_write(c, duty_to_high(u), 0);
            else
                valves_write(c, 0, duty_to_high(-u));
        }
    }
    if (latched_any)
        f |= F_FAULT | F_OFF;
    else if (!ctrl_on)
        f |= F_OFF;
    ctrl_flags = f;
}

ISR(TIMER1_COMPA_vect)
{
    uint32_t t_entry = cycles_now();
    uint32_t t0;
    uint16_t raw[NCH], c;
#ifdef PLANT_SIM
    raw[0] = plant_adc[0];
    raw[1] = plant_adc[1];
    raw[2] = plant_adc[2];
    plant_step();
    sim_fault_step(tick_count);
    plant_sample();
    t0 = cycles_now();
#else
    t0 = t_entry;
    raw[0] = adc_res[0];
    raw[1] = adc_res[1];
    raw[2] = adc_res[2];
    adc_ch = 0;                          /* the next chain */
    ADMUX = _BV(REFS0);
    ADCSRA |= _BV(ADSC);
#endif
    control_step(raw);
    c = cyc_since(t0);
    cyc_ctrl = c;
    if (c > cyc_ctrl_max)
        cyc_ctrl_max = c;
    tick_count++;
    c = cyc_since(t_entry);
    isr_cyc_sum += c;
    if (c > isr_cyc_max)
        isr_cyc_max = c;
}

static void tick_init(void)
{
    TCCR1A = 0;
    TCCR1B = _BV(WGM12);
    TCNT1 = 0;
    OCR1A = (uint16_t)(TICK_COUNTS - 1UL);
    TIFR1 = _BV(OCF1A);
    TIMSK1 = _BV(OCIE1A);
    TCCR1B = _BV(WGM12) | _BV(CS10);
}

static void cycle_counter_init(void)
{
    uint32_t a, b;
    TCCR5A = 0;
    TCCR5B = 0;
    TCNT5 = 0;
    TIFR5 = _BV(TOV5);
    TIMSK5 = _BV(TOIE5);
    TCCR5B = _BV(CS50);
    a = cycles_now();
    b = cycles_now();
    cyc_ovh = (uint16_t)(b - a);
}

static void work_calibrate(void)
{
    work_t w;
    cyc_work_ovh = 0;
    work_start(&w);
    cyc_work_ovh = (uint16_t)work_cycles(&w);
}

/* ------------------------------------------------------------- main loop */

static uint32_t ticks_now(void)
{
    uint32_t t;
    cli();
    t = tick_count;
    sei();
    return t;
}

/* the tip setpoint (um) as received, and the solve it is waiting for */
static int32_t tip_set_um[3];
static uint8_t tip_pending;
static uint32_t tip_cmd_tick;            /* tick the setpoint arrived */
static uint32_t inv_tick = 0xffffffffUL; /* tick of the last solve */
static int8_t inv_status;
static int32_t tip_goal_um[3];           /* the tip the solve reaches (forward of its pressures) */
static uint32_t inv_runs;
static uint32_t cyc_inverse_max, cyc_forward_max, cyc_telemetry_max;
static line_t q_line;
static uint8_t q_pending;

/* the forward map on the measured pressures: the tip estimate */
static S_TIP est;
static int8_t est_status;
static uint32_t fwd_tick;
static uint32_t wd_gap_max, wd_last, wd_tick;

/* The watchdog is reset once per tick that the main loop sees advance, between its tasks too (a
 * long inverse and a telemetry line in one pass must not add up to the watchdog period). */
static void wd_feed(void)
{
#if CONTROLLER_WATCHDOG >= 0
    uint32_t t = ticks_now();
    if (t != wd_tick) {
        uint32_t now = cycles_now();
        if (now - wd_last > wd_gap_max)
            wd_gap_max = now - wd_last;
        wd_last = now;
        wd_tick = t;
        wdt_reset();
    }
#endif
}

static uint16_t rx_rejected;
static uint8_t fault_reported[NCH];

static void set_pressures(const float p[NCH], uint8_t clamped)
{
    uint8_t sreg = SREG;
    cli();
    p_set[0] = p[0];
    p_set[1] = p[1];
    p_set[2] = p[2];
    ctrl_on = 1;
    off_vent = 0;
    ctrl_flags = (uint8_t)((ctrl_flags & (uint8_t)~F_CLAMPED) | (clamped ? F_CLAMPED : 0u));
    SREG = sreg;
}

static uint8_t parse_i32(const char **sp, int32_t *out)
{
    const char *s = *sp;
    int32_t v = 0;
    uint8_t neg = 0, nd = 0;
    while (*s == ' ')
        s++;
    if (*s == '-' || *s == '+') {
        neg = (uint8_t)(*s == '-');
        s++;
    }
    while (*s >= '0' && *s <= '9') {
        if (nd >= 9u)
            return 0;
        v = v * 10 + (*s - '0');
        nd++;
        s++;
    }
    if (nd == 0u || !(*s == ' ' || *s == '\0'))
        return 0;
    *out = neg ? -v : v;
    *sp = s;
    return 1;
}

/* exactly three numbers, then only spaces */
static uint8_t parse3(const char *s, int32_t v[3])
{
    uint8_t i;
    for (i = 0; i < 3u; i++)
        if (!parse_i32(&s, &v[i]))
            return 0;
    while (*s == ' ')
        s++;
    return (uint8_t)(*s == '\0');
}

static void reject(uint8_t code)
{
    line_t l;
    rx_rejected++;
    ln_start(&l, 'e');
    ln_u32(&l, code);
    ln_str_P(&l, (const char *)pgm_read_word(&error_names[code - 1u]));
    tx_line(l.b, ln_end(&l));
}

static uint8_t hex_value(char c)
{
    if (c >= '0' && c <= '9')
        return (uint8_t)(c - '0');
    if (c >= 'A' && c <= 'F')
        return (uint8_t)(c - 'A' + 10);
    if (c >= 'a' && c <= 'f')
        return (uint8_t)(c - 'a' + 10);
    return 0xffu;
}

/* d <ticks> <isr max> <control max> <inverse max> <inverse runs> <forward max> <telemetry max>
 *   <longest watchdog gap, cycles> <lines dropped> <lines rejected> */
static void summary(void)
{
    line_t l;
    uint32_t tick;
    uint16_t im, cm;
    cli();
    tick = tick_count;
    im = isr_cyc_max;
    cm = cyc_ctrl_max;
    sei();
    ln_start(&l, 'd');
    ln_u32(&l, tick);
    ln_u32(&l, im);
    ln_u32(&l, cm);
    ln_u32(&l, cyc_inverse_max);
    ln_u32(&l, inv_runs);
    ln_u32(&l, cyc_forward_max);
    ln_u32(&l, cyc_telemetry_max);
    ln_u32(&l, wd_gap_max);
    ln_u32(&l, tx_dropped);
    ln_u32(&l, rx_rejected);
    tx_line(l.b, ln_end(&l));
}

static void reply_config(void)
{
    /* i <loop Hz> <inverse div> <forward div> <telemetry div> <pwm top> <baud> <P_FS> <P_LIMIT>
     *   <P_MAX> <watchdog ms> <checksum mode> */
    line_t l;
    ln_start(&l, 'i');
    ln_u32(&l, CTRL_LOOP_HZ);
    ln_u32(&l, INVERSE_DIV);
    ln_u32(&l, FORWARD_DIV);
    ln_u32(&l, TELEMETRY_DIV);
    ln_u32(&l, PWM_TOP);
    ln_u32(&l, UART_BAUD);
    ln_i32(&l, round_i32(XDCR_P_FS));
    ln_i32(&l, round_i32(P_LIMIT));
    ln_i32(&l, round_i32(S_P_MAX));
#if CONTROLLER_WATCHDOG >= 0
    ln_u32(&l, 16UL << CONTROLLER_WATCHDOG);
#else
    ln_u32(&l, 0);
#endif
    ln_u32(&l, cks_mode);
    tx_line(l.b, ln_end(&l));
}

static void command(char *s)
{
    line_t l;
    int32_t v[3];
    char c;
    char *star = strchr(s, '*');
    uint8_t i;
    if (star != NULL) {
        uint8_t h = hex_value(star[1]), g = hex_value(star[2]);
        if (h > 15u || g > 15u || star[3] != '\0'
            || xor_sum(s, (uint8_t)(star - s)) != (uint8_t)((h << 4) | g)) {
            reject(E_CHECKSUM);
            return;
        }
        *star = '\0';
    } else if (cks_mode) {
        reject(E_NOCHECK);
        return;
    }
    c = s[0];
    if ((c == 's' || c == 'p') && s[1] == ' ') {
        if (!parse3(s + 1, v)) {
            reject(E_NUMBER);
            return;
        }
        if (any_fault()) {
            reject(E_FAULT);
            return;
        }
        ln_start(&l, 'a');
        l.b[l.n++] = ' ';
        l.b[l.n++] = c;
        if (c == 's') {                  /* a tip setpoint, um: solved in the background */
            for (i = 0; i < 3u; i++) {
                tip_set_um[i] = v[i];
                ln_i32(&l, v[i]);
            }
            tip_pending = 1;
            tip_cmd_tick = ticks_now();
        } else {                         /* three pressures, Pa, clamped to the model's range */
            float p[NCH];
            uint8_t clamped = 0;
            for (i = 0; i < NCH; i++) {
                p[i] = (float)v[i];
                if (p[i] < S_P_MIN) {
                    p[i] = S_P_MIN;
                    clamped = 1;
                } else if (p[i] > S_P_MAX) {
                    p[i] = S_P_MAX;
                    clamped = 1;
                }
                ln_i32(&l, round_i32(p[i]));
            }
            tip_pending = 0;
            set_pressures(p, clamped);
        }
        tx_line(l.b, ln_end(&l));
    } else if (c == 'x' && s[1] == '\0') {
        cli();
        ctrl_on = 0;
        off_vent = 0;
        sei();
        tip_pending = 0;
        ln_start(&l, 'a');
        ln_str_P(&l, PSTR(" x"));
        tx_line(l.b, ln_end(&l));
    } else if (c == 'r' && s[1] == '\0') {
        uint8_t was[NCH];
        cli();
        if (fault_cond[0] | fault_cond[1] | fault_cond[2]) {
            sei();
            reject(E_ACTIVE);
            return;
        }
        for (i = 0; i < NCH; i++) {
            was[i] = fault_latched[i];
            fault_latched[i] = 0;
        }
        fault_new = 0;
        ctrl_on = 0;
        off_vent = 0;
        sei();
        for (i = 0; i < NCH; i++)
            fault_reported[i] = 0;
        tip_pending = 0;
        ln_start(&l, 'a');
        ln_str_P(&l, PSTR(" r"));
        for (i = 0; i < NCH; i++)
            ln_u32(&l, was[i]);
        tx_line(l.b, ln_end(&l));
    } else if (c == 'k' && s[1] == ' ' && (s[2] == '0' || s[2] == '1') && s[3] == '\0') {
        cks_mode = (uint8_t)(s[2] - '0');
        ln_start(&l, 'a');
        ln_str_P(&l, PSTR(" k"));
        ln_u32(&l, cks_mode);
        tx_line(l.b, ln_end(&l));
    } else if (c == '?' && s[1] == '\0') {
        reply_config();
    } else if (c == 'c' && s[1] == '\0') {
        summary();
    } else {
        reject(E_COMMAND);
    }
}

#define CMD_MAX 47u
static char cmd_buf[CMD_MAX + 1u];
static uint8_t cmd_len, ln_active, ln_err;
static uint32_t ln_t0;

static void ln_fail(uint8_t code, uint32_t now)
{
    if (!ln_active) {
        ln_active = 1;
        ln_t0 = now;
    }
    if (!ln_err)
        ln_err = code;
}

static void ln_reset(void)
{
    cmd_len = 0;
    ln_active = 0;
    ln_err = 0;
}

/* The single-MPAM firmware's receiver (docs/controller.md, "UART protocol"), lines of up to
 * CMD_MAX characters. */
static void rx_task(void)
{
    uint32_t now = ticks_now();
    if (ln_active && now - ln_t0 >= RX_TIMEOUT_TICKS) {
        reject(ln_err ? ln_err : E_TIMEOUT);
        ln_reset();
    }
    while (rx_tail != rx_head) {
        uint8_t ch = rx_buf[rx_tail];
        uint8_t st = rx_st[rx_tail];
        rx_tail = (uint8_t)((rx_tail + 1u) & (RX_SIZE - 1u));
        if (st & _BV(DOR0))
            ln_fail(E_OVERRUN, now);
        if (st & (_BV(FE0) | _BV(UPE0))) {
            ln_fail(E_FRAMING, now);
            continue;
        }
        if (ch == '\n' || ch == '\r') {
            if (!ln_active)
                continue;
            if (ln_err) {
                reject(ln_err);
                ln_reset();
            } else {
                cmd_buf[cmd_len] = '\0';
                ln_reset();
                command(cmd_buf);
            }
            return;
        }
        if (!ln_active) {
            ln_active = 1;
            ln_t0 = now;
        }
        if (ch < 0x20u || ch > 0x7eu)
            ln_fail(E_BYTE, now);
        else if (cmd_len < CMD_MAX)
            cmd_buf[cmd_len++] = (char)ch;
        else
            ln_fail(E_LONG, now);
    }
}

/* The effector inverse for a pending tip setpoint, at most every INVERSE_DIV ticks; the reply
 * "q <ms> <x y z set um> <p1 p2 p3 Pa> <status> <x y z reached um> <cycles>": an unreachable
 * setpoint (status 4) goes to the nearest reachable tip, the one given. */
static void inverse_task(void)
{
    uint32_t now = ticks_now();
    S_REAL t[3], p[3];
    S_TIP reach;
    float ps[NCH];
    work_t w;
    uint32_t cyc;
    line_t l;
    uint8_t i;
    int st;
    if (!tip_pending || any_fault())
        return;
    if (inv_tick != 0xffffffffUL && now - inv_tick < INVERSE_DIV)
        return;
    inv_tick = now;
    tip_pending = 0;
    for (i = 0; i < 3u; i++)
        t[i] = (S_REAL)tip_set_um[i] * 1.0e-6f;
    work_start(&w);
    st = S_INVERSE(t, p);
    cyc = work_cycles(&w);
    if (cyc > cyc_inverse_max)
        cyc_inverse_max = cyc;
    inv_runs++;
    for (i = 0; i < NCH; i++)
        ps[i] = p[i];
    set_pressures(ps, (uint8_t)(st == S_UNREACHABLE));
    inv_status = (int8_t)st;
    (void)S_FORWARD(p, &reach);
    tip_goal_um[0] = round_i32(reach.x * 1.0e6f);
    tip_goal_um[1] = round_i32(reach.y * 1.0e6f);
    tip_goal_um[2] = round_i32(reach.z * 1.0e6f);
    ln_start(&l, 'q');
    ln_u32(&l, now);
    for (i = 0; i < 3u; i++)
        ln_i32(&l, tip_set_um[i]);
    for (i = 0; i < NCH; i++)
        ln_i32(&l, round_i32(p[i]));
    ln_i32(&l, st);
    for (i = 0; i < 3u; i++)
        ln_i32(&l, tip_goal_um[i]);
    ln_u32(&l, cyc);
    ln_end(&l);
    q_line = l;
    q_pending = 1;
}

/* the solve's "q" line, retried until it fits the transmit buffer (telemetry may fill it) */
static void q_task(void)
{
    if (q_pending && q_line.n <= tx_free()) {
        tx_line(q_line.b, q_line.n);
        q_pending = 0;
    }
}

/* the forward map on the measured pressures, every FORWARD_DIV ticks: the tip estimate */
static void forward_task(void)
{
    uint32_t now = ticks_now(), cyc;
    S_REAL p[3];
    work_t w;
    if (fwd_tick != 0u && now - fwd_tick < FORWARD_DIV)
        return;
    fwd_tick = now;
    cli();
    p[0] = p_meas[0];
    p[1] = p_meas[1];
    p[2] = p_meas[2];
    sei();
    work_start(&w);
    est_status = (int8_t)S_FORWARD(p, &est);
    cyc = work_cycles(&w);
    if (cyc > cyc_forward_max)
        cyc_forward_max = cyc;
}

/* f <ms> <channel> <new fault bits> <p_meas Pa> <adc code> <names>: once per newly latched
 * fault of a channel (retried until it fits). */
static void fault_task(void)
{
    line_t l;
    uint8_t c;
    for (c = 0; c < NCH; c++) {
        uint8_t lat, nw;
        uint32_t tick;
        uint16_t adc;
        float p;
        cli();
        lat = fault_latched[c];
        tick = fault_tick;
        adc = fault_adc[c];
        p = fault_p[c];
        sei();
        nw = (uint8_t)(lat & (uint8_t)~fault_reported[c]);
        if (!nw)
            continue;
        ln_start(&l, 'f');
        ln_u32(&l, tick);
        ln_u32(&l, (uint32_t)c + 1u);
        ln_u32(&l, nw);
        ln_i32(&l, round_i32(p));
        ln_u32(&l, adc);
        ln_names(&l, nw, fault_names, 6);
        if (tx_line(l.b, ln_end(&l)))
            fault_reported[c] |= nw;
    }
}

static uint32_t telem_next;

/* signed valve command, 1e-4: inflate duty (+) or bleed duty (-) */
static int32_t valve_1e4(uint16_t hi_in, uint16_t hi_out)
{
    uint32_t k = (655360000UL + (PWM_TOP + 1UL) / 2u) / (PWM_TOP + 1UL);
    if (hi_in)
        return (int32_t)(((uint32_t)hi_in * k + 32768UL) >> 16);
    return -(int32_t)(((uint32_t)hi_out * k + 32768UL) >> 16);
}

/* t <ms> <x y z set um> <x y z goal um> <x y z estimated um> <p_set 1..3 Pa> <p_meas 1..3 Pa>
 *   <valve 1..3, 1e-4> <cycles ISR this tick> <flags> <faults (ch1 | ch2 << 8 | ch3 << 16)>
 *   [<plant p 1..3 Pa>, PLANT_SIM only] */
static void telemetry_task(void)
{
    line_t l;
    uint32_t tick, cyc;
    work_t w;
    float pm[NCH], ps[NCH];
    uint16_t hi[NCH], ho[NCH], cc;
    uint8_t fl, fa[NCH], i;
#ifdef PLANT_SIM
    float pp[NCH];
#endif
    cli();
    tick = tick_count;
    for (i = 0; i < NCH; i++) {
        pm[i] = p_meas[i];
        ps[i] = p_set[i];
        hi[i] = ocr_in[i];
        ho[i] = ocr_out[i];
        fa[i] = fault_latched[i];
#ifdef PLANT_SIM
        pp[i] = plant_p[i];
#endif
    }
    cc = cyc_ctrl;
    fl = ctrl_flags;
    sei();
    if (est_status != 0)
        fl |= F_MODEL;
    if (tick < telem_next)
        return;
    telem_next = tick - tick % TELEMETRY_DIV + TELEMETRY_DIV;
    work_start(&w);
    ln_start(&l, 't');
    ln_u32(&l, tick);
    for (i = 0; i < 3u; i++)
        ln_i32(&l, tip_set_um[i]);
    for (i = 0; i < 3u; i++)
        ln_i32(&l, tip_goal_um[i]);
    ln_i32(&l, round_i32(est.x * 1.0e6f));
    ln_i32(&l, round_i32(est.y * 1.0e6f));
    ln_i32(&l, round_i32(est.z * 1.0e6f));
    for (i = 0; i < NCH; i++)
        ln_i32(&l, round_i32(ps[i]));
    for (i = 0; i < NCH; i++)
        ln_i32(&l, round_i32(pm[i]));
    for (i = 0; i < NCH; i++)
        ln_i32(&l, valve_1e4(hi[i], ho[i]));
    ln_u32(&l, cc);
    ln_u32(&l, fl);
    ln_u32(&l, (uint32_t)fa[0] | ((uint32_t)fa[1] << 8) | ((uint32_t)fa[2] << 16));
#ifdef PLANT_SIM
    for (i = 0; i < NCH; i++)
        ln_i32(&l, round_i32(pp[i]));
#endif
    tx_telemetry(l.b, ln_end(&l));  /* yields to replies (serial.h) */
    cyc = work_cycles(&w);
    if (cyc > cyc_telemetry_max)
        cyc_telemetry_max = cyc;
}

static void banner(uint8_t cause)
{
    line_t l;
    ln_start(&l, '#');
    ln_str_P(&l, PSTR(" MPAM end-effector controller, scene " C_STR(SCENE)));
    tx_line_wait(l.b, ln_end(&l));
    ln_start(&l, 'o');
    ln_u32(&l, cyc_ovh);
    ln_u32(&l, cyc_work_ovh);
    tx_line_wait(l.b, ln_end(&l));
    ln_start(&l, 'b');
    ln_u32(&l, cause);
    if (cause & 0x1fu)
        ln_names(&l, cause, reset_names, 5);
    else
        ln_str_P(&l, PSTR(" unknown"));
    tx_line_wait(l.b, ln_end(&l));
}

#ifdef PLANT_SIM
typedef struct {
    uint16_t ms;
    char cmd;                            /* 's' (tip setpoint x y z, um), 'r' (clear), 'x' (off) */
    int32_t x, y, z;
} sim_step_t;
static const sim_step_t sim_script[] PROGMEM = {SIM_SCRIPT};
static uint8_t sim_next;

static void rx_inject(const char *s, uint8_t n)
{
    uint8_t i;
    for (i = 0; i < n; i++) {
        uint8_t next;
        cli();
        next = (uint8_t)((rx_head + 1u) & (RX_SIZE - 1u));
        if (next != rx_tail) {
            rx_buf[rx_head] = (uint8_t)s[i];
            rx_st[rx_head] = 0;
            rx_head = next;
        }
        sei();
    }
}

static void sim_task(void)
{
    uint32_t tick = ticks_now();
    if (sim_next < sizeof sim_script / sizeof sim_script[0]
        && tick >= pgm_read_word(&sim_script[sim_next].ms)) {
        line_t l;
        uint8_t save = cks_mode;
        char cmd = (char)pgm_read_byte(&sim_script[sim_next].cmd);
        cks_mode = 0;
        ln_start(&l, cmd);
        if (cmd == 's') {
            ln_i32(&l, (int32_t)pgm_read_dword(&sim_script[sim_next].x));
            ln_i32(&l, (int32_t)pgm_read_dword(&sim_script[sim_next].y));
            ln_i32(&l, (int32_t)pgm_read_dword(&sim_script[sim_next].z));
        }
        rx_inject(l.b, ln_end(&l));
        cks_mode = save;
        sim_next++;
    }
    if (tick >= SIM_END_MS) {
        wdt_disable();
        while (tx_head != tx_tail) {
        }
        summary();
        tx_line_wait("done\n", 5);
        while (tx_head != tx_tail) {
        }
        while (!(UCSR0A & _BV(UDRE0))) {
        }
        cli();
        valves_write(0, 0, 0);
        valves_write(1, 0, 0);
        valves_write(2, 0, 0);
        set_sleep_mode(SLEEP_MODE_PWR_DOWN);
        sleep_enable();
        for (;;)
            sleep_cpu();
    }
}
#endif

int main(void)
{
    uint8_t cause = boot_mcusr;
    uint8_t c;
    pwm_init();
    uart_init();
    cycle_counter_init();
    adc_init();
    for (c = 0; c < NCH; c++) {
        if (cause & _BV(WDRF))
            fault_latched[c] |= FAULT_WDT;
        if (cause & _BV(BORF))
            fault_latched[c] |= FAULT_BOR;
    }
    sei();
    work_calibrate();
    banner(cause);
    tick_init();
    wd_last = cycles_now();
    for (;;) {
        uint32_t t;
        rx_task();
        wd_feed();
        inverse_task();
        q_task();
        wd_feed();
        forward_task();
        wd_feed();
        fault_task();
        telemetry_task();
        wd_feed();
#ifdef PLANT_SIM
        sim_task();
#endif
        t = ticks_now();
        cli();
        if (tick_count == t && rx_head == rx_tail) {
            set_sleep_mode(SLEEP_MODE_IDLE);
            sleep_enable();
            sei();
            sleep_cpu();
            sleep_disable();
        }
        sei();
    }
}
