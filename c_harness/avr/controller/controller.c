/*
 * controller.c: displacement controller for one miniaturized McKibben actuator (MPAM)
 * on an Arduino Mega 2560 (ATmega2560, 16 MHz). See docs/controller.md.
 *
 *   A0  <- ratiometric pressure transducer (Honeywell ABP/SSC type, 10 %..90 % Vsupply)
 *   D6  -> OC4A: PWM to the driver of the proportional INFLATE valve (from the reservoir)
 *   D7  -> OC4B: PWM to the driver of the proportional BLEED valve (to atmosphere)
 *   D0/D1 UART0 (USB serial): setpoints in, telemetry out
 *
 * Every 1 ms (Timer1 CTC) the tick interrupt reads the ADC (the conversion started one
 * tick earlier), scales it to a pressure, checks it (sensor range, over-pressure,
 * plausibility of the pressure rise while inflating) in every state, runs a PI loop on
 * pressure with anti-windup while the controller is on and writes the two valve duties
 * (Timer4 fast PWM). A fault latches: the valves stay in the safe state (inflate closed,
 * bleed fully open) until the clear command "r" is accepted. The main loop, woken by the
 * tick, runs the generated static model <scene>_forward on that tick's pressure (the
 * model's displacement estimate), parses commands from the UART receive ring buffer (a
 * setpoint dl goes through <scene>_inverse once, when it arrives), reports faults and
 * sends telemetry from a transmit ring buffer, and resets the watchdog while ticks
 * advance. The pressure loop therefore keeps its 1 kHz rate whatever the model costs; the
 * model's estimate is refreshed every tick as long as control + model fit into one tick,
 * which the firmware measures (Timer5, clk/1, free running) and reports.
 *
 * At reset, before the C start-up, boot_safe() (section .init3) closes the inflate valve,
 * sets the bleed valve (BOOT_BLEED_OPEN; always open after a watchdog or brown-out reset),
 * saves the reset cause and starts the watchdog (CONTROLLER_WATCHDOG).
 *
 * -DPLANT_SIM: the ADC is replaced by a first-order pneumatic plant integrated in the
 * tick interrupt, a scripted setpoint sequence is fed through the receive path, and the
 * run ends with cli(); sleep_cpu() (simavr exits). Output lines never contain '.'
 * (simavr shows the newline as '.').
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

/* ------------------------------------------------------------------ the scene */

#ifndef SCENE
#define SCENE mpam60
#endif
#ifndef SCENE_UC
#define SCENE_UC MPAM60
#endif
#define C_CAT_(a, b) a##b
#define C_CAT(a, b) C_CAT_(a, b)
#define C_STR_(x) #x
#define C_STR(x) C_STR_(x)
#include C_STR(SCENE.h)

#define S_FORWARD     C_CAT(SCENE, _forward)
#define S_INVERSE     C_CAT(SCENE, _inverse)
#define S_STATE       C_CAT(SCENE, _state)
#define S_REAL        C_CAT(SCENE, _real)
#define S_P_MIN       C_CAT(SCENE_UC, _P_MIN)
#define S_P_MAX       C_CAT(SCENE_UC, _P_MAX)
#define S_HAS_INVERSE C_CAT(SCENE_UC, _HAS_INVERSE)

#if !S_HAS_INVERSE
#error "the controller needs a scene with inverse = true"
#endif

/* The model build (config.h MODEL_Q15): a float build, <scene>_forward(float Pa), or a q15 build
 * (docs/q15.md), <scene>_forward(uint16_t code) with int16_t fields. The rest of the firmware sees
 * Pa and m either way, through MODEL_FORWARD, MODEL_INVERSE and MODEL_DL. */
#define S_IS_Q15      C_CAT(SCENE_UC, _Q15)   /* 1 in a q15 header; an undefined name (0) otherwise */
#if MODEL_Q15 != 0 && MODEL_Q15 != 1
#error "MODEL_Q15 must be 0 (a float build) or 1 (a q15 build)"
#endif
#if MODEL_Q15
#if !S_IS_Q15
#error "MODEL_Q15 = 1 needs a q15 build (real = \"q15\"), e.g. make SCENE=mpam60_q15 CONFIG=-DMODEL_Q15=1"
#endif
#define S_DL_SCALE    C_CAT(SCENE_UC, _DL_SCALE)
#define S_PA_PER_CODE C_CAT(SCENE_UC, _PA_PER_CODE)

/* p (Pa) -> the nearest code, clamped to [0, 65535], with the float contract's status for p outside
 * [P_MIN, P_MAX] (1 below, 2 above, 3 NaN), then the q15 forward map. */
static int q15_forward_pa(float p, S_STATE *out)
{
    const float c = (p - S_P_MIN) * (1.0f / S_PA_PER_CODE);
    uint16_t code;
    int st = 0;
    if (c != c) {
        code = 0u;
        st = 3;
    } else if (c < 0.0f) {
        code = 0u;
        st = p < S_P_MIN ? 1 : 0;
    } else if (c >= 65535.0f) {
        code = 65535u;
        st = p > S_P_MAX ? 2 : 0;
    } else {
        code = (uint16_t)(c + 0.5f);
    }
    (void)S_FORWARD(code, out);
    return st;
}

/* dl (m) -> the nearest raw dl (clamped to int16), the q15 inverse, its code -> Pa. */
static int q15_inverse_pa(float dl, float *p)
{
    const float r = dl * (1.0f / S_DL_SCALE);
    int16_t raw;
    uint16_t code = 0u;
    int st;
    if (!(r > -32768.0f)) {              /* also NaN: the inverse answers UNREACHABLE */
        raw = -32768;
    } else if (r >= 32767.0f) {
        raw = 32767;
    } else {
        raw = (int16_t)(r < 0.0f ? r - 0.5f : r + 0.5f);
    }
    st = S_INVERSE(raw, &code);
    *p = S_P_MIN + (float)code * S_PA_PER_CODE;
    return st;
}
#define MODEL_FORWARD(p, out) q15_forward_pa((p), (out))
#define MODEL_INVERSE(dl, p)  q15_inverse_pa((dl), (p))
#define MODEL_DL(s)           ((float)(s).dl * S_DL_SCALE)
#else
#if S_IS_Q15
#error "this is a q15 build: set MODEL_Q15 = 1 (make ... CONFIG=-DMODEL_Q15=1)"
#endif
typedef char scene_real_must_be_float[(sizeof(S_REAL) == sizeof(float)) ? 1 : -1];
#define MODEL_FORWARD(p, out) S_FORWARD((p), (out))
#define MODEL_INVERSE(dl, p)  S_INVERSE((dl), (p))
#define MODEL_DL(s)           ((s).dl)
#endif

/* --------------------------------------------------------- derived constants */

#define TICK_COUNTS (F_CPU / CTRL_LOOP_HZ)            /* Timer1 counts per tick */
#if TICK_COUNTS > 65536UL || TICK_COUNTS < 2000UL
#error "CTRL_LOOP_HZ out of range (Timer1 at clk/1; the ADC needs ~1700 cycles)"
#endif
#define TICK_S (1.0f / (float)CTRL_LOOP_HZ)
#if PWM_TOP < 99U || PWM_TOP > 65534U
#error "PWM_TOP out of range"
#endif
#if ADC_CHANNEL < 0 || ADC_CHANNEL > 7
#error "ADC_CHANNEL must be 0..7 (A0..A7)"
#endif
#if CONTROLLER_WATCHDOG < -1 || CONTROLLER_WATCHDOG > 9
#error "CONTROLLER_WATCHDOG must be an avr/wdt.h WDTO_ constant (0..9) or -1 (off)"
#endif
#if BOOT_BLEED_OPEN != 0 && BOOT_BLEED_OPEN != 1
#error "BOOT_BLEED_OPEN must be 0 or 1"
#endif

/* p = adc * ADC_GAIN + ADC_OFFSET (config.h: the transducer's transfer function). */
#define ADC_GAIN   (XDCR_P_FS / (XDCR_OUT_SPAN * ADC_COUNTS))
#define ADC_OFFSET ((ADC_CODE_OFFSET / ADC_COUNTS - XDCR_OUT_MIN) / XDCR_OUT_SPAN * XDCR_P_FS)

/* plausibility (config.h): window in ticks, duty threshold in timer counts, rise in codes */
#define PL_TICKS ((uint16_t)((PLAUS_WINDOW_MS * CTRL_LOOP_HZ + 500UL) / 1000UL))
#if PLAUS_WINDOW_MS < 2 || (PLAUS_WINDOW_MS * CTRL_LOOP_HZ) / 1000UL > 200UL
#error "PLAUS_WINDOW_MS out of range (2 ms .. 200 ticks)"
#endif
#define PL_HI_MIN ((uint16_t)(PLAUS_DUTY * (float)(PWM_TOP + 1UL) + 0.5f))
#define PL_RISE_CODES ((int16_t)(PLAUS_MIN_RISE / ADC_GAIN + 0.999f))  /* ceil */
#define RX_TIMEOUT_TICKS ((uint32_t)((RX_LINE_TIMEOUT_MS * CTRL_LOOP_HZ + 999UL) / 1000UL))

#define HI_FULL ((uint16_t)(PWM_TOP + 1UL))   /* timer counts high per period at 100 % */

/* status flags (telemetry): conditions of this tick, and the state */
#define F_SENSOR   0x01u   /* ADC code outside the fault window */
#define F_OVERP    0x02u   /* p_meas > P_LIMIT */
#define F_OFF      0x04u   /* not regulating: controller off, or a fault latched */
#define F_CLAMPED  0x08u   /* last setpoint was outside the model's range: clamped */
#define F_SAT      0x10u   /* PI output saturated */
#define F_MODEL    0x20u   /* the model's input was outside [P_MIN, P_MAX] (status != 0) */
#define F_FAULT    0x40u   /* a fault is latched: valves in the safe state */

/* latched faults (telemetry column "fault", event line "f") */
#define FAULT_SENSOR_LO 0x01u  /* ADC code below ADC_FAULT_LO (open sensor, 0 V) */
#define FAULT_SENSOR_HI 0x02u  /* ADC code above ADC_FAULT_HI (short to 5 V, beyond range) */
#define FAULT_OVERP     0x04u  /* p_meas > P_LIMIT */
#define FAULT_NO_RISE   0x08u  /* inflating without the pressure rise (plausibility) */
#define FAULT_WDT       0x10u  /* the last reset was the watchdog's */
#define FAULT_BOR       0x20u  /* the last reset was a brown-out */

/* rejection reasons: "e <code> <name>" */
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

/* MCUSR as found at reset (PORF 0x01, EXTRF 0x02, BORF 0x04, WDRF 0x08, JTRF 0x10).
 * .noinit: the C start-up, which runs after .init3, must not clear it. */
static uint8_t boot_mcusr __attribute__((section(".noinit")));

/* First code after reset, called from .init3 (the stack pointer and r1 = 0 are set by
 * then; .data and .bss are not yet): inflate valve closed, bleed valve open after a
 * watchdog or brown-out reset (or with BOOT_BLEED_OPEN), otherwise closed; then the reset
 * cause is saved and the watchdog started (a watchdog reset leaves it running at 16 ms:
 * this sets the period). During reset itself the pins are inputs and the drivers'
 * pull-downs close both valves. An ordinary function called from .init3 rather than a
 * naked one in it: -fstack-usage cannot size naked functions. */
void boot_safe(void) __attribute__((used, noinline));
void boot_safe(void)
{
    uint8_t m = MCUSR;
    uint8_t vent = (uint8_t)(BOOT_BLEED_OPEN || (m & (_BV(WDRF) | _BV(BORF))));
    PORTH = (uint8_t)((PORTH & (uint8_t)~(_BV(PH3) | _BV(PH4))) | (vent ? _BV(PH4) : 0u));
    DDRH |= _BV(PH3) | _BV(PH4);         /* OC4A = D6 inflate, OC4B = D7 bleed */
    MCUSR = 0;
    boot_mcusr = m;
#if CONTROLLER_WATCHDOG >= 0
    wdt_enable(CONTROLLER_WATCHDOG);
#else
    wdt_disable();
#endif
}
__asm__(".section .init3,\"ax\",@progbits\n\tcall boot_safe\n\t.text\n");

/* ------------------------------------ Timer5 cycle counter, UART0, line builder */

#include "../common/serial.h"

/* --------------------------------------------------- state shared with the ISR */

/* written by the main loop (with interrupts off), read by the tick ISR */
static volatile float p_set;             /* Pa */
static volatile uint8_t ctrl_on;
static volatile uint8_t off_vent = BOOT_BLEED_OPEN; /* off after boot: bleed open, not hold */

/* written by the tick ISR, read by the main loop with interrupts off */
static volatile uint32_t tick_count;     /* ticks (ms at 1 kHz) since start */
static volatile float p_meas;            /* Pa, this tick */
static volatile uint16_t adc_raw;
static volatile uint16_t ocr_in, ocr_out; /* high cycles per PWM period (0 = closed) */
static volatile uint8_t ctrl_flags;
static volatile uint16_t cyc_ctrl;       /* cycles of this tick's control part */
static volatile uint16_t cyc_ctrl_max;
static volatile uint32_t isr_cyc_sum;    /* cycles spent inside the tick ISR, total */
static volatile uint16_t isr_cyc_max;

/* faults: set by the ISR; cleared only by the main loop ("r", interrupts off) */
static volatile uint8_t fault_latched;   /* FAULT_* bits latched so far */
static volatile uint8_t fault_cond;      /* FAULT_* conditions present at the last tick */
static volatile uint32_t fault_tick;     /* tick at which a fault bit was last newly latched */
static volatile uint16_t fault_adc;      /* its ADC code and pressure */
static volatile float fault_p;

static float integ;                      /* PI integrator (ISR only) */
static uint16_t pl_hist[PL_TICKS];       /* plausibility: ADC codes of the last ticks */
static uint8_t pl_idx, pl_n;             /* ISR only */
static uint16_t cyc_work_ovh;            /* cycles of an empty work_start/work_cycles */

/* Cycles of a piece of main-loop work: wall cycles minus the tick ISRs that interrupted
 * it (their bodies as measured inside; entry/exit, ~80 cycles each, stay counted, as do
 * the short UART and Timer5 interrupts). Main loop only (enables interrupts). */
typedef struct {
    uint32_t t0, isr0;
} work_t;

/* Clock and ISR total are read in one critical section: a tick ISR is either in both
 * differences or in neither. */
__attribute__((noinline))
static void work_start(work_t *w)
{
    cli();
    w->t0 = cycles_locked();
    w->isr0 = isr_cyc_sum;
    sei();
}

__attribute__((noinline))
static uint16_t work_cycles(const work_t *w)
{
    uint32_t d, isr;
    cli();
    d = cycles_locked() - w->t0;
    isr = isr_cyc_sum - w->isr0;
    sei();
    isr += cyc_work_ovh;
    d = d > isr ? d - isr : 0u;
    return d > 0xffffu ? 0xffffu : (uint16_t)d;
}

/* ------------------------------------------------------------------- valves */

/* d in [0, 1] (the caller guarantees it) -> timer clocks high per period. */
static uint16_t duty_to_high(float d)
{
    uint16_t n = (uint16_t)(d * (float)(PWM_TOP + 1UL) + 0.5f);
    return n > HI_FULL ? HI_FULL : n;
}

/* high = timer clocks high per period, 0..PWM_TOP+1. Fast PWM, non-inverting: the
 * output is high for OCR4x + 1 clocks. 0 and 100 % disconnect the pin from the timer and
 * drive it from PORTH (low / high): no 62.5 ns spike per period, and the same pin state
 * as boot_safe() sets. The port bit is set before the timer lets go of the pin. */
static void valve_in_write(uint16_t hi)
{
    if (hi == 0u) {
        PORTH &= (uint8_t)~_BV(PH3);
        TCCR4A &= (uint8_t)~_BV(COM4A1);
    } else if (hi >= HI_FULL) {
        PORTH |= _BV(PH3);
        TCCR4A &= (uint8_t)~_BV(COM4A1);
    } else {
        OCR4A = hi - 1u;
        TCCR4A |= _BV(COM4A1);
    }
}

static void valve_out_write(uint16_t hi)
{
    if (hi == 0u) {
        PORTH &= (uint8_t)~_BV(PH4);
        TCCR4A &= (uint8_t)~_BV(COM4B1);
    } else if (hi >= HI_FULL) {
        PORTH |= _BV(PH4);
        TCCR4A &= (uint8_t)~_BV(COM4B1);
    } else {
        OCR4B = hi - 1u;
        TCCR4A |= _BV(COM4B1);
    }
}

/* The valve that closes is written first: switching from bleed to inflate (or back)
 * never has both open, not even for the few cycles between the two writes. */
static void valves_write(uint16_t hi_in, uint16_t hi_out)
{
    hi_in = hi_in > HI_FULL ? HI_FULL : hi_in;
    hi_out = hi_out > HI_FULL ? HI_FULL : hi_out;
    if (hi_in == 0u) {
        valve_in_write(0);
        valve_out_write(hi_out);
    } else {
        valve_out_write(hi_out);
        valve_in_write(hi_in);
    }
    ocr_in = hi_in;
    ocr_out = hi_out;
}

/* u in [-1, 1]: > 0 inflate, < 0 bleed. */
static void valves_command(float u)
{
    uint16_t a = 0, b = 0;
    if (u > VALVE_U_NEUTRAL) {
        /* constant conditions: folded at compile time */
        a = duty_to_high(VALVE_IN_MIN_DUTY > 0.0f
                         ? VALVE_IN_MIN_DUTY + (1.0f - VALVE_IN_MIN_DUTY) * u : u);
    } else if (u < -VALVE_U_NEUTRAL) {
        b = duty_to_high(VALVE_OUT_MIN_DUTY > 0.0f
                         ? VALVE_OUT_MIN_DUTY - (1.0f - VALVE_OUT_MIN_DUTY) * u : -u);
    }
    valves_write(a, b);
}

/* Timer4: mode 14 fast PWM, TOP = ICR4, clk/1; outputs disconnected (the pins keep the
 * state boot_safe() gave them until the first tick). */
static void pwm_init(void)
{
    TCCR4A = _BV(WGM41);
    TCCR4B = _BV(WGM43) | _BV(WGM42);
    ICR4 = PWM_TOP;
    OCR4A = 0;
    OCR4B = 0;
    TCCR4B = _BV(WGM43) | _BV(WGM42) | _BV(CS40);
}

/* ---------------------------------------------------------- pressure input */

#ifdef PLANT_SIM
static float plant_p = PLANT_P0;         /* Pa, the simulated actuator pressure */
static uint16_t plant_adc;               /* code "converted" at the last tick */

/* Duty the pin really outputs: (OCR4x + 1) / (TOP + 1) when connected to the timer,
 * else the port bit. */
static float pin_duty(uint8_t com_bit, uint8_t port_bit, uint16_t ocr)
{
    if (!(TCCR4A & _BV(com_bit))) {
        return (PORTH & _BV(port_bit)) ? 1.0f : 0.0f;
    }
    return (float)(ocr + 1u) * (1.0f / (float)(PWM_TOP + 1UL));
}

static void plant_step(void)
{
    float d_in = pin_duty(COM4A1, PH3, OCR4A);
    float d_out = pin_duty(COM4B1, PH4, OCR4B);
    float p = plant_p;
    p += (PLANT_K_IN * d_in * (PLANT_P_SUPPLY - p) - PLANT_K_OUT * d_out * p - PLANT_K_LEAK * p)
         * (TICK_S / PLANT_TAU);
    if (p < 0.0f) {
        p = 0.0f;
    }
    plant_p = p;
}

/* The code the ATmega2560's ADC gives for the transducer at pressure p. */
static uint16_t plant_adc_code(float p)
{
    float v = (XDCR_OUT_MIN + XDCR_OUT_SPAN * (p / XDCR_P_FS)) * 1024.0f;
    if (!(v > 0.0f)) {
        return 0;
    }
    if (v >= 1023.0f) {
        return 1023;
    }
    return (uint16_t)v;                  /* floor */
}
#endif

static void adc_init(void)
{
#ifndef PLANT_SIM
    DIDR0 = _BV(ADC_CHANNEL);            /* digital input off on the analog pin */
    ADMUX = _BV(REFS0) | (ADC_CHANNEL & 0x07); /* AVCC reference (ratiometric) */
    ADCSRB = 0;                          /* MUX5 = 0: ADC0..7 (no auto trigger: ADATE = 0) */
    ADCSRA = _BV(ADEN) | _BV(ADPS2) | _BV(ADPS1) | _BV(ADPS0); /* 125 kHz ADC clock */
    ADCSRA |= _BV(ADSC);                 /* first conversion (25 ADC clocks) */
    while (ADCSRA & _BV(ADSC)) {
    }
    ADCSRA |= _BV(ADSC);                 /* the one the first tick reads */
#else
    plant_adc = plant_adc_code(plant_p);
#endif
}

/* ------------------------------------------------------------- control tick */

/* Safety first, in every state (off, on, fault): sensor window, over-pressure and the
 * plausibility of the pressure rise while inflating; any of them latches a fault, and
 * a latched fault holds the valves in the safe state (inflate closed, bleed fully
 * open). Only then, with no fault latched, the controller's state: off = both valves
 * closed (hold), on = PI. */
static void control_step(uint16_t raw)
{
    float p = (float)raw * ADC_GAIN + ADC_OFFSET;
    uint8_t f = (uint8_t)(ctrl_flags & F_CLAMPED);
    uint8_t cond = 0, latched;
    uint16_t old;
    if (raw < ADC_FAULT_LO) {
        cond = FAULT_SENSOR_LO;
        f |= F_SENSOR;
    } else if (raw > ADC_FAULT_HI) {
        cond = FAULT_SENSOR_HI;
        f |= F_SENSOR;
    }
    if (p > P_LIMIT) {
        cond |= FAULT_OVERP;
        f |= F_OVERP;
    }
    /* Plausibility: the inflate valve was open at least PLAUS_DUTY during each of the
     * last PL_TICKS + 1 ticks, so the pressure must have risen by PLAUS_MIN_RISE over the
     * last PL_TICKS samples. */
    old = pl_hist[pl_idx];
    pl_hist[pl_idx] = raw;
    if (++pl_idx >= PL_TICKS) {
        pl_idx = 0;
    }
    if (ocr_in >= PL_HI_MIN) {
        if (pl_n <= PL_TICKS) {
            pl_n++;
        }
        if (pl_n > PL_TICKS && (int16_t)(raw - old) < PL_RISE_CODES) {
            cond |= FAULT_NO_RISE;
        }
    } else {
        pl_n = 0;
    }
    latched = fault_latched;
    if (cond & (uint8_t)~latched) {
        latched |= cond;
        fault_latched = latched;
        fault_tick = tick_count;
        fault_adc = raw;
        fault_p = p;
    }
    fault_cond = cond;
    if (latched) {
        f |= F_FAULT | F_OFF;
        integ = 0.0f;
        valves_write(0, HI_FULL);
    } else if (!ctrl_on) {
        f |= F_OFF;
        integ = 0.0f;
        valves_write(0, off_vent ? HI_FULL : 0u);
    } else {
        float e = p_set - p;
        float up = PI_KP * e;
        float v = up + integ;
        float u;
        /* conditional integration: only near the setpoint (|e| < PI_I_BAND), and not
         * while the output is saturated and e pushes it further out */
        if (__builtin_fabsf(e) < PI_I_BAND
            && !((v >= 1.0f && e > 0.0f) || (v <= -1.0f && e < 0.0f))) {
            integ += (PI_KI * TICK_S) * e;
            if (integ > PI_I_MAX) {
                integ = PI_I_MAX;
            } else if (integ < -PI_I_MAX) {
                integ = -PI_I_MAX;
            }
        }
        u = up + integ;
        if (u > 1.0f) {
            u = 1.0f;
            f |= F_SAT;
        } else if (u < -1.0f) {
            u = -1.0f;
            f |= F_SAT;
        }
        valves_command(u);
    }
    p_meas = p;
    adc_raw = raw;
    ctrl_flags = f;
}

ISR(TIMER1_COMPA_vect)
{
    uint32_t t_entry = cycles_now();
    uint32_t t0;
    uint16_t raw, c;
#ifdef PLANT_SIM
    raw = plant_adc;                     /* sampled one tick ago, like the real ADC */
    plant_step();                        /* the plant over the last tick */
    plant_adc = plant_adc_code(plant_p); /* sample now, read at the next tick */
    t0 = cycles_now();                   /* the plant is not part of the loop's cost */
#else
    t0 = t_entry;
    raw = ADC;                           /* conversion started at the previous tick */
    ADCSRA |= _BV(ADSC);
#endif
    control_step(raw);
    c = cyc_since(t0);
    cyc_ctrl = c;
    if (c > cyc_ctrl_max) {
        cyc_ctrl_max = c;
    }
    tick_count++;
    c = cyc_since(t_entry);
    isr_cyc_sum += c;
    if (c > isr_cyc_max) {
        isr_cyc_max = c;
    }
}

static void tick_init(void)
{
    TCCR1A = 0;
    TCCR1B = _BV(WGM12);                 /* CTC, TOP = OCR1A, stopped */
    TCNT1 = 0;
    OCR1A = (uint16_t)(TICK_COUNTS - 1UL);
    TIFR1 = _BV(OCF1A);
    TIMSK1 = _BV(OCIE1A);
    TCCR1B = _BV(WGM12) | _BV(CS10);     /* clk/1 */
}

static void cycle_counter_init(void)
{
    uint32_t a, b;
    TCCR5A = 0;
    TCCR5B = 0;
    TCNT5 = 0;
    TIFR5 = _BV(TOV5);
    TIMSK5 = _BV(TOIE5);
    TCCR5B = _BV(CS50);                  /* normal mode, clk/1, free running */
    a = cycles_now();
    b = cycles_now();
    cyc_ovh = (uint16_t)(b - a);
}

static void work_calibrate(void)
{
    work_t w;
    cyc_work_ovh = 0;
    work_start(&w);
    cyc_work_ovh = work_cycles(&w);
}

/* ------------------------------------------------------------- main loop */

static S_STATE model;                    /* the model at the last processed tick */
static int8_t model_status;
static uint32_t model_tick;              /* tick of the last model evaluation */
static uint32_t model_runs, model_skipped;
static uint16_t cyc_model, cyc_model_min = 0xffffu, cyc_model_max;
static uint16_t cyc_loop, cyc_loop_min = 0xffffu, cyc_loop_max; /* control + model */
static uint16_t cyc_inverse_max, cyc_telemetry_max;
static int32_t dl_set_um;                /* setpoint as received, um */
static uint16_t rx_rejected;             /* lines rejected */
static uint8_t fault_reported;           /* latched bits already sent as "f" lines */

static uint32_t ticks_now(void)
{
    uint32_t t;
    cli();
    t = tick_count;
    sei();
    return t;
}

static void model_task(void)
{
    uint32_t tick;
    float p;
    uint16_t cc, cm;
    uint32_t d;
    work_t w;
    cli();
    tick = tick_count;
    p = p_meas;
    cc = cyc_ctrl;
    sei();
    if (tick == model_tick) {
        return;
    }
    if (model_runs != 0u && tick - model_tick > 1u) {
        model_skipped += tick - model_tick - 1u;
    }
    model_tick = tick;
    work_start(&w);
    model_status = (int8_t)MODEL_FORWARD(p, &model);
    cm = work_cycles(&w);
    cyc_model = cm;
    if (cm < cyc_model_min) {
        cyc_model_min = cm;
    }
    if (cm > cyc_model_max) {
        cyc_model_max = cm;
    }
    d = (uint32_t)cc + cm;
    cyc_loop = d > 0xffffu ? 0xffffu : (uint16_t)d;
    if (cyc_loop < cyc_loop_min) {
        cyc_loop_min = cyc_loop;
    }
    if (cyc_loop > cyc_loop_max) {
        cyc_loop_max = cyc_loop;
    }
    model_runs++;
}

/* d <ticks> <model runs> <model ticks skipped> <loop min> <loop max> <control max>
 *   <model min> <model max> <tick ISR max> <inverse max> <telemetry max>
 *   <lines dropped> <lines rejected> */
static void summary(void)
{
    line_t l;
    uint32_t tick;
    uint16_t ccm, im;
    cli();
    tick = tick_count;
    ccm = cyc_ctrl_max;
    im = isr_cyc_max;
    sei();
    ln_start(&l, 'd');
    ln_u32(&l, tick);
    ln_u32(&l, model_runs);
    ln_u32(&l, model_skipped);
    ln_u32(&l, cyc_loop_min);
    ln_u32(&l, cyc_loop_max);
    ln_u32(&l, ccm);
    ln_u32(&l, cyc_model_min);
    ln_u32(&l, cyc_model_max);
    ln_u32(&l, im);
    ln_u32(&l, cyc_inverse_max);
    ln_u32(&l, cyc_telemetry_max);
    ln_u32(&l, tx_dropped);
    ln_u32(&l, rx_rejected);
    tx_line(l.b, ln_end(&l));
}

static void set_pressure(float p, uint8_t clamped)
{
    uint8_t sreg = SREG;
    cli();
    p_set = p;
    ctrl_on = 1;
    off_vent = 0;
    ctrl_flags = (uint8_t)((ctrl_flags & (uint8_t)~F_CLAMPED) | (clamped ? F_CLAMPED : 0u));
    SREG = sreg;
}

/* Parse "[spaces]<signed decimal>[spaces]" ; 0 on error. */
static uint8_t parse_i32(const char *s, int32_t *out)
{
    int32_t v = 0;
    uint8_t neg = 0, nd = 0;
    while (*s == ' ') {
        s++;
    }
    if (*s == '-' || *s == '+') {
        neg = (uint8_t)(*s == '-');
        s++;
    }
    while (*s >= '0' && *s <= '9') {
        if (nd >= 9u) {
            return 0;                    /* |v| < 1e9 */
        }
        v = v * 10 + (*s - '0');
        nd++;
        s++;
    }
    while (*s == ' ') {
        s++;
    }
    if (nd == 0u || *s != '\0') {
        return 0;
    }
    *out = neg ? -v : v;
    return 1;
}

/* "e <code> <name>": the answer to every rejected line. */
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
    if (c >= '0' && c <= '9') {
        return (uint8_t)(c - '0');
    }
    if (c >= 'A' && c <= 'F') {
        return (uint8_t)(c - 'A' + 10);
    }
    if (c >= 'a' && c <= 'f') {
        return (uint8_t)(c - 'a' + 10);
    }
    return 0xffu;
}

static void reply_config(void)
{
    /* i <loop Hz> <telemetry div> <pwm top> <baud> <P_FS Pa> <P_LIMIT Pa> <P_MAX Pa>
     *   <watchdog ms> <plaus duty 1e-4> <plaus window ms> <plaus rise Pa>
     *   <rx timeout ms> <checksum mode> */
    line_t l;
    ln_start(&l, 'i');
    ln_u32(&l, CTRL_LOOP_HZ);
    ln_u32(&l, TELEMETRY_DIV);
    ln_u32(&l, PWM_TOP);
    ln_u32(&l, UART_BAUD);
    ln_i32(&l, round_i32(XDCR_P_FS));
    ln_i32(&l, round_i32(P_LIMIT));
    ln_i32(&l, round_i32(S_P_MAX));
#if CONTROLLER_WATCHDOG >= 0
    ln_u32(&l, 16UL << CONTROLLER_WATCHDOG);   /* nominal: 2048 << n cycles of 128 kHz */
#else
    ln_u32(&l, 0);
#endif
    ln_u32(&l, (uint32_t)round_i32(PLAUS_DUTY * 1.0e4f));
    ln_u32(&l, PLAUS_WINDOW_MS);
    ln_i32(&l, round_i32(PLAUS_MIN_RISE));
    ln_u32(&l, RX_LINE_TIMEOUT_MS);
    ln_u32(&l, cks_mode);
    tx_line(l.b, ln_end(&l));
}

/* One complete, clean line (printable ASCII only, at most CMD_MAX characters). */
static void command(char *s)
{
    line_t l;
    int32_t v;
    char c;
    char *star = strchr(s, '*');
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
    if (c == 's' || c == 'p') {
        float p;
        int st;
        if (!parse_i32(s + 1, &v)) {
            reject(E_NUMBER);
            return;
        }
        if (fault_latched) {
            reject(E_FAULT);             /* clear it first ("r") */
            return;
        }
        if (c == 's') {
            work_t w;
            uint16_t ci;
            work_start(&w);
            st = MODEL_INVERSE((float)v * 1.0e-6f, &p);   /* um -> m -> Pa, once */
            ci = work_cycles(&w);
            if (ci > cyc_inverse_max) {
                cyc_inverse_max = ci;
            }
            dl_set_um = v;
        } else {
            S_STATE s1;
            p = (float)v;
            st = 0;
            if (p < S_P_MIN) {
                p = S_P_MIN;
                st = 1;
            } else if (p > S_P_MAX) {
                p = S_P_MAX;
                st = 2;
            }
            (void)MODEL_FORWARD(p, &s1);
            dl_set_um = round_i32(MODEL_DL(s1) * 1.0e6f);
        }
        set_pressure(p, (uint8_t)(st != 0));
        ln_start(&l, 'a');
        l.b[l.n++] = ' ';
        l.b[l.n++] = c;
        ln_i32(&l, dl_set_um);
        ln_i32(&l, round_i32(p));
        ln_i32(&l, st);
        tx_line(l.b, ln_end(&l));
    } else if (c == 'x' && s[1] == '\0') {
        cli();
        ctrl_on = 0;                     /* a latched fault stays latched */
        off_vent = 0;                    /* hold */
        sei();
        ln_start(&l, 'a');
        ln_str_P(&l, PSTR(" x"));
        tx_line(l.b, ln_end(&l));
    } else if (c == 'r' && s[1] == '\0') {
        uint8_t was;
        cli();
        was = fault_latched;
        if (fault_cond) {
            sei();
            reject(E_ACTIVE);            /* the cause is still there */
            return;
        }
        fault_latched = 0;
        ctrl_on = 0;                     /* cleared to off (hold): a new setpoint restarts */
        off_vent = 0;
        sei();
        fault_reported = 0;
        ln_start(&l, 'a');
        ln_str_P(&l, PSTR(" r"));
        ln_u32(&l, was);
        tx_line(l.b, ln_end(&l));
    } else if (c == 'k' && (s[1] == ' ') && (s[2] == '0' || s[2] == '1') && s[3] == '\0') {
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

/* The line being received: at most CMD_MAX printable characters; the first error, if
 * any, rejects it when it ends (terminator) or times out. */
#define CMD_MAX 31u
static char cmd_buf[CMD_MAX + 1u];
static uint8_t cmd_len, ln_active, ln_err;
static uint32_t ln_t0;                   /* tick of its first byte */

static void ln_fail(uint8_t code, uint32_t now)
{
    if (!ln_active) {
        ln_active = 1;
        ln_t0 = now;
    }
    if (!ln_err) {
        ln_err = code;
    }
}

static void ln_reset(void)
{
    cmd_len = 0;
    ln_active = 0;
    ln_err = 0;
}

/* Consume received bytes up to the end of one line (at most one command per call). A
 * line ends with '\n' or '\r' (empty lines are ignored, so "\r\n" is one terminator).
 * Rejected: a frame with a framing (or parity) error, bytes lost before a frame
 * (overrun), a byte outside printable ASCII 0x20..0x7e, more than CMD_MAX characters,
 * a line whose first byte is older than RX_LINE_TIMEOUT_MS. */
static void rx_task(void)
{
    uint32_t now = ticks_now();
    if (ln_active && now - ln_t0 >= RX_TIMEOUT_TICKS) {
        reject(ln_err ? ln_err : E_TIMEOUT);
        ln_reset();
    }
    while (rx_tail != rx_head) {
        uint8_t c = rx_buf[rx_tail];
        uint8_t st = rx_st[rx_tail];
        rx_tail = (uint8_t)((rx_tail + 1u) & (RX_SIZE - 1u));
        if (st & _BV(DOR0)) {
            ln_fail(E_OVERRUN, now);     /* the lost bytes belong to this line */
        }
        if (st & (_BV(FE0) | _BV(UPE0))) {
            ln_fail(E_FRAMING, now);     /* the frame is garbage, even if it reads '\n' */
            continue;
        }
        if (c == '\n' || c == '\r') {
            if (!ln_active) {
                continue;
            }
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
        if (c < 0x20u || c > 0x7eu) {
            ln_fail(E_BYTE, now);
        } else if (cmd_len < CMD_MAX) {
            cmd_buf[cmd_len++] = (char)c;
        } else {
            ln_fail(E_LONG, now);
        }
    }
}

/* f <ms> <new fault bits> <p_meas Pa> <adc code> <names of the new bits>: once per newly
 * latched fault (retried until the line fits in the transmit buffer). */
static void fault_task(void)
{
    line_t l;
    uint8_t lat, nw;
    uint32_t tick;
    uint16_t adc;
    float p;
    cli();
    lat = fault_latched;
    tick = fault_tick;
    adc = fault_adc;
    p = fault_p;
    sei();
    if (!(lat & (uint8_t)~fault_reported)) {
        return;
    }
    nw = (uint8_t)(lat & (uint8_t)~fault_reported);
    ln_start(&l, 'f');
    ln_u32(&l, tick);
    ln_u32(&l, nw);
    ln_i32(&l, round_i32(p));
    ln_u32(&l, adc);
    ln_names(&l, nw, fault_names, 6);
    if (tx_line(l.b, ln_end(&l))) {
        fault_reported |= nw;
    }
}

static uint32_t telem_next;

/* high cycles per period -> duty in 1e-4 (multiply-shift, no division) */
#define DUTY_K ((655360000UL + (PWM_TOP + 1UL) / 2u) / (PWM_TOP + 1UL))
static uint16_t duty_1e4(uint16_t hi)
{
    return (uint16_t)(((uint32_t)hi * DUTY_K + 32768UL) >> 16);
}

/* t <ms> <dl_set um> <p_set Pa> <p_meas Pa> <dl_model um> <inflate duty 1e-4>
 *   <bleed duty 1e-4> <cycles control> <cycles model> <cycles loop max> <flags>
 *   <model ticks skipped> <fault> [<plant p Pa>, PLANT_SIM only] */
static void telemetry_task(void)
{
    line_t l;
    uint32_t tick;
    work_t w;
    float pm, ps;
    uint16_t hi_in, hi_out, cc;
    uint8_t fl, fa;
#ifdef PLANT_SIM
    float pp;
#endif
    uint16_t c;
    cli();
    tick = tick_count;
    pm = p_meas;
    ps = p_set;
    hi_in = ocr_in;
    hi_out = ocr_out;
    cc = cyc_ctrl;
    fl = ctrl_flags;
    fa = fault_latched;
#ifdef PLANT_SIM
    pp = plant_p;
#endif
    sei();
    if (model_status != 0) {
        fl |= F_MODEL;
    }
    if (tick < telem_next) {
        return;
    }
    telem_next = tick - tick % TELEMETRY_DIV + TELEMETRY_DIV;
    work_start(&w);
    ln_start(&l, 't');
    ln_u32(&l, tick);
    ln_i32(&l, dl_set_um);
    ln_i32(&l, round_i32(ps));
    ln_i32(&l, round_i32(pm));
    ln_i32(&l, round_i32(MODEL_DL(model) * 1.0e6f));
    ln_u32(&l, duty_1e4(hi_in));
    ln_u32(&l, duty_1e4(hi_out));
    ln_u32(&l, cc);
    ln_u32(&l, cyc_model);
    ln_u32(&l, cyc_loop_max);
    ln_u32(&l, fl);
    ln_u32(&l, model_skipped);
    ln_u32(&l, fa);
#ifdef PLANT_SIM
    ln_i32(&l, round_i32(pp));
#endif
    tx_telemetry(l.b, ln_end(&l));  /* yields to replies (serial.h) */
    c = work_cycles(&w);
    if (c > cyc_telemetry_max) {
        cyc_telemetry_max = c;
    }
}

static void banner(uint8_t cause)
{
    line_t l;
    ln_start(&l, '#');
    ln_str_P(&l, PSTR(" MPAM controller, scene " C_STR(SCENE)));
    tx_line_wait(l.b, ln_end(&l));
    ln_start(&l, '#');
    ln_str_P(&l, PSTR(" t ms dl_set_um p_set_Pa p_meas_Pa dl_model_um in_1e-4 out_1e-4"
                      " cyc_ctrl cyc_model cyc_loop_max flags skipped fault"));
#ifdef PLANT_SIM
    ln_str_P(&l, PSTR(" p_plant_Pa"));
#endif
    tx_line_wait(l.b, ln_end(&l));
    /* o <cycles of the timer reads, subtracted: in the ISR> <in the main loop> */
    ln_start(&l, 'o');
    ln_u32(&l, cyc_ovh);
    ln_u32(&l, cyc_work_ovh);
    tx_line_wait(l.b, ln_end(&l));
    /* b <MCUSR at reset> <names of its bits>: the reset cause */
    ln_start(&l, 'b');
    ln_u32(&l, cause);
    if (cause & 0x1fu) {
        ln_names(&l, cause, reset_names, 5);
    } else {
        ln_str_P(&l, PSTR(" unknown"));  /* e.g. a bootloader cleared MCUSR */
    }
    tx_line_wait(l.b, ln_end(&l));
}

#ifdef PLANT_SIM
typedef struct {
    uint16_t ms;
    int32_t dl_um;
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

/* Feed the script's setpoints through the receive path; end the run. */
static void sim_task(void)
{
    uint32_t tick = ticks_now();
    if (sim_next < sizeof sim_script / sizeof sim_script[0]) {
        uint16_t ms = pgm_read_word(&sim_script[sim_next].ms);
        if (tick >= ms) {
            line_t l;
            uint8_t save = cks_mode;
            cks_mode = 0;                /* a plain command line, no "*hh" */
            ln_start(&l, 's');
            ln_i32(&l, (int32_t)pgm_read_dword(&sim_script[sim_next].dl_um));
            rx_inject(l.b, ln_end(&l));
            cks_mode = save;
            sim_next++;
        }
    }
    if (tick >= SIM_END_MS) {
        wdt_disable();                   /* the waits below do not feed it */
        while (tx_head != tx_tail) {     /* room for the summary */
        }
        summary();
        tx_line_wait("done\n", 5);
        while (tx_head != tx_tail) {
        }
        while (!(UCSR0A & _BV(UDRE0))) {
        }
        cli();
        valves_write(0, 0);
        set_sleep_mode(SLEEP_MODE_PWR_DOWN);
        sleep_enable();
        for (;;) {
            sleep_cpu();                 /* simavr: sleeping with interrupts off = exit */
        }
    }
}
#endif

int main(void)
{
    uint8_t cause = boot_mcusr;          /* saved by boot_safe() */
    uint32_t wd_tick = 0;
    (void)wd_tick;
    pwm_init();
    uart_init();
    cycle_counter_init();
    adc_init();
    if (cause & _BV(WDRF)) {
        fault_latched |= FAULT_WDT;      /* the firmware hung: stay safe until "r" */
    }
    if (cause & _BV(BORF)) {
        fault_latched |= FAULT_BOR;
    }
    sei();
    work_calibrate();
    banner(cause);
    tick_init();
    for (;;) {
        model_task();
        rx_task();
        fault_task();
        telemetry_task();
#ifdef PLANT_SIM
        sim_task();
#endif
#if CONTROLLER_WATCHDOG >= 0
        if (model_tick != wd_tick) {     /* ticks advance and the main loop runs */
            wd_tick = model_tick;
            wdt_reset();
        }
#endif
        /* Sleep until the next interrupt if there is nothing to do. sei; sleep is
         * atomic: an interrupt arriving after the check wakes the sleep. */
        cli();
        if (tick_count == model_tick && rx_head == rx_tail) {
            set_sleep_mode(SLEEP_MODE_IDLE);
            sleep_enable();
            sei();
            sleep_cpu();
            sleep_disable();
        }
        sei();
    }
}
