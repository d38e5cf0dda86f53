/*
 * config.h: the configurable constants of the three-MPAM end-effector firmware
 * (effector_controller.c, docs/effector_controller.md).
 *
 * Every constant is guarded by #ifndef, so it can be changed here or on the make command line,
 * e.g.  make hex CONFIG='-DP_LIMIT=700000.0f -DINVERSE_DIV=5U'
 *
 * The transducer, safety, PI and valve constants mean what they mean for the single-MPAM
 * firmware (c_harness/avr/controller/config.h, docs/controller.md) and have its defaults; they
 * apply to each of the three channels.  Units: SI (Pa gauge, s, m), duties 0..1, float constants
 * with the f suffix (-Wdouble-promotion -Werror).
 */
#ifndef EFFECTOR_CONFIG_H
#define EFFECTOR_CONFIG_H

/* ------------------------------------------------------------------ timing */

/* The pressure loops' rate, Hz (Timer1 CTC at clk/1): 16,000 cycles per tick at 1 kHz. */
#ifndef CTRL_LOOP_HZ
#define CTRL_LOOP_HZ 1000UL
#endif
/* The effector inverse runs in the background for a new tip setpoint at most every INVERSE_DIV
 * ticks (10 -> 100 Hz: a setpoint stream is followed at 100 Hz); the forward map (the tip
 * estimate from the measured pressures, for the telemetry) every FORWARD_DIV ticks. */
#ifndef INVERSE_DIV
#define INVERSE_DIV 10U
#endif
#ifndef FORWARD_DIV
#define FORWARD_DIV 10U
#endif
/* Telemetry: one line every TELEMETRY_DIV ticks (50 -> 20 Hz; a line is about 150 bytes, 13 ms
 * of the link at 115200 baud, so 20 Hz uses a quarter of it). */
#ifndef TELEMETRY_DIV
#define TELEMETRY_DIV 50U
#endif

/* UART0 as in the single-MPAM firmware: 115200 8N1, lines of at most CMD_MAX characters, a
 * partial line discarded after RX_LINE_TIMEOUT_MS, optional NMEA checksums. */
#ifndef UART_BAUD
#define UART_BAUD 115200UL
#endif
#ifndef UART_BAUD_TOL
#define UART_BAUD_TOL 3
#endif
#ifndef RX_LINE_TIMEOUT_MS
#define RX_LINE_TIMEOUT_MS 100UL
#endif
#ifndef UART_CHECKSUM
#define UART_CHECKSUM 0
#endif

/* ------------------------------------------------------ pressure transducers */

/* One ratiometric transducer per MPAM, on A0, A1, A2 (the same type on all three). */
#ifndef XDCR_P_FS
#define XDCR_P_FS 1034214.0f        /* Pa, full scale (150 psi gauge) */
#endif
#ifndef XDCR_OUT_MIN
#define XDCR_OUT_MIN 0.10f
#endif
#ifndef XDCR_OUT_SPAN
#define XDCR_OUT_SPAN 0.80f
#endif
#ifndef ADC_COUNTS
#define ADC_COUNTS 1024.0f
#endif
#ifndef ADC_CODE_OFFSET
#define ADC_CODE_OFFSET 0.5f
#endif
#ifndef ADC_FAULT_LO
#define ADC_FAULT_LO 41U
#endif
#ifndef ADC_FAULT_HI
#define ADC_FAULT_HI 983U
#endif

/* ----------------------------------------------------------------- safety */

#ifndef P_LIMIT
#define P_LIMIT 850000.0f           /* Pa, per channel, every state */
#endif
#ifndef CONTROLLER_WATCHDOG
#define CONTROLLER_WATCHDOG WDTO_15MS
#endif
#ifndef BOOT_BLEED_OPEN
#define BOOT_BLEED_OPEN 0
#endif
#ifndef PLAUS_DUTY
#define PLAUS_DUTY 0.5f
#endif
#ifndef PLAUS_WINDOW_MS
#define PLAUS_WINDOW_MS 20UL
#endif
#ifndef PLAUS_MIN_RISE
#define PLAUS_MIN_RISE 10000.0f
#endif

/* --------------------------------------------------------- PI on pressure */

#ifndef PI_KP
#define PI_KP 5.0e-6f
#endif
#ifndef PI_KI
#define PI_KI 1.0e-4f
#endif
#ifndef PI_I_BAND
#define PI_I_BAND 20000.0f
#endif
#ifndef PI_I_MAX
#define PI_I_MAX 0.5f
#endif

/* ------------------------------------------------------------------ valves */

/* Timer4 (inflate valves: OC4A D6, OC4B D7, OC4C D8) and Timer3 (bleed valves: OC3A D5,
 * OC3B D2, OC3C D3), fast PWM, TOP = PWM_TOP, clk/1: 2 kHz. */
#ifndef PWM_TOP
#define PWM_TOP 7999U
#endif

/* --------------------------------------------- plant model (make sim only) */

/* -DPLANT_SIM: three first-order pneumatic plants, as the single-MPAM firmware's, one per MPAM. */
#ifndef PLANT_P_SUPPLY
#define PLANT_P_SUPPLY 1.0e6f
#endif
#ifndef PLANT_TAU
#define PLANT_TAU 0.05f
#endif
#ifndef PLANT_K_IN
#define PLANT_K_IN 1.0f
#endif
#ifndef PLANT_K_OUT
#define PLANT_K_OUT 1.0f
#endif
#ifndef PLANT_K_LEAK
#define PLANT_K_LEAK 0.01f
#endif

/* SIM_PRESET=1: the fault scenario of tests/test_effector_controller.py: channel 2's sensor open at
 * 400 ms (a setpoint at 600 ms and a clear at 700 ms refused), repaired at 800 ms, cleared at 900,
 * a setpoint at 1000, channel 3 over-pressurised (plant at 900 kPa) at 1500 ms. */
#if defined(SIM_PRESET) && SIM_PRESET == 1
#define SIM_SCRIPT \
    { 100U, 's', 0L, 0L, 42000L }, { 600U, 's', 10000L, 0L, 40000L }, { 700U, 'r', 0L, 0L, 0L }, \
    { 900U, 'r', 0L, 0L, 0L }, { 1000U, 's', -5000L, 8660L, 40000L }
#define SIM_FAULTS { 400U, 1U, 1U, 0L }, { 800U, 1U, 0U, 0L }, { 1500U, 2U, 3U, 900000L }, { 0U, 255U, 0U, 0L }
#define SIM_END_MS 1800U
#endif

/* Scripted commands fed through the UART receive path at the given ms: { ms, 's', x, y, z } a tip
 * setpoint (um), { ms, 'r', 0, 0, 0 } a clear, { ms, 'x', 0, 0, 0 } off. Default: tip steps across
 * eff3's workspace (docs/effector_controller.md), the last one unreachable. */
#ifndef SIM_SCRIPT
#define SIM_SCRIPT \
    { 100U, 's', 0L, 0L, 42000L }, { 500U, 's', 10000L, 0L, 40000L }, { 900U, 's', -5000L, 8660L, 40000L }, \
    { 1300U, 's', -6000L, -9000L, 38500L }, { 1700U, 's', 0L, 0L, 44000L }, { 2100U, 's', 0L, 0L, 37000L }, \
    { 2500U, 's', 30000L, 0L, 30000L }
#endif
#ifndef SIM_END_MS
#define SIM_END_MS 2900U
#endif
/* Scripted faults (sim only): { ms, channel 0..2, kind, value }: kind 1 forces the channel's
 * ADC code to value, 2 freezes it at its present code, 3 sets the plant pressure to value Pa.
 * Empty by default ({ 0, 255, 0, 0 } is the end marker). */
#ifndef SIM_FAULTS
#define SIM_FAULTS { 0U, 255U, 0U, 0L }
#endif

#endif /* EFFECTOR_CONFIG_H */
