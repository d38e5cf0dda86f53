/*
 * config.h: the configurable constants of the MPAM controller firmware (controller.c).
 *
 * Every constant is guarded by #ifndef, so it can be changed here or overridden on the
 * make command line without editing this file, e.g.
 *
 *     make hex CONFIG='-DXDCR_P_FS=689476.0f -DPI_KP=4.0e-6f'
 *
 * Units: SI (Pa gauge, s), duties as fractions 0..1. Float constants need the f suffix
 * (the build uses -Wdouble-promotion -Werror). docs/controller.md describes each group.
 */
#ifndef CONTROLLER_CONFIG_H
#define CONTROLLER_CONFIG_H

/* ------------------------------------------------------------------- model */

/* The generated model the firmware runs (make SCENE=<name>): 0 = a float build (real = "float",
 * the default scene mpam60), 1 = a q15 build (real = "q15", docs/q15.md: integer code, no float),
 * e.g. make sim SCENE=mpam60_q15 CONFIG=-DMODEL_Q15=1. The firmware converts the measured pressure
 * to the nearest code (and a setpoint dl to the nearest raw dl) in float; a mismatch between this
 * switch and the scene's header is a compile-time error. */
#ifndef MODEL_Q15
#define MODEL_Q15 0
#endif

/* ------------------------------------------------------------------ timing */

/* Control loop rate, Hz. Timer1 in CTC mode at clk/1: OCR1A = F_CPU / CTRL_LOOP_HZ - 1,
 * which must fit 16 bits (CTRL_LOOP_HZ >= 245 at 16 MHz). The whole budget of one tick
 * is F_CPU / CTRL_LOOP_HZ cycles (16,000 at 1 kHz). */
#ifndef CTRL_LOOP_HZ
#define CTRL_LOOP_HZ 1000UL
#endif

/* Telemetry: one line every TELEMETRY_DIV ticks (20 -> 50 Hz at 1 kHz). A line is about
 * 75 bytes: at 115200 baud (11.5 bytes/ms) 50 Hz uses a third of the link. */
#ifndef TELEMETRY_DIV
#define TELEMETRY_DIV 20U
#endif

/* UART0 (the Mega's USB serial, pins 0/1). util/setbaud.h picks UBRR and U2X;
 * BAUD_TOL is the accepted baud error in percent (115200 at 16 MHz is +2.1 %, the
 * same as the Arduino core; 38400 is +0.2 %). */
#ifndef UART_BAUD
#define UART_BAUD 115200UL
#endif
#ifndef UART_BAUD_TOL
#define UART_BAUD_TOL 3
#endif

/* A partial line (no '\n' or '\r' yet) whose first byte is older than this is
 * discarded ("e 5 timeout"): a line cut short cannot merge with the next one. 31 bytes
 * take 2.7 ms at 115200 baud; 100 ms leaves room for USB-serial latency (the Mega's
 * 16U2 forwards within a few ms). Interactive terminals must send whole lines. */
#ifndef RX_LINE_TIMEOUT_MS
#define RX_LINE_TIMEOUT_MS 100UL
#endif
/* Checksums (NMEA style: "<line>*hh", hh = XOR of all bytes before '*', two hex digits):
 * 0 = optional (a line with "*hh" is checked, one without is accepted; output plain),
 * 1 = required (lines without are rejected, "e 9 no_checksum"; every output line ends
 * in "*hh"). The command "k 0" / "k 1" switches at run time. */
#ifndef UART_CHECKSUM
#define UART_CHECKSUM 0
#endif

/* ------------------------------------------------------ pressure transducer */

/* Ratiometric transducer with analog output, e.g. Honeywell ABP/SSC "...150PGAA5":
 * Vout = Vsupply * (XDCR_OUT_MIN + XDCR_OUT_SPAN * p / XDCR_P_FS), p gauge in
 * [0, XDCR_P_FS]; 10 %..90 % transfer function -> MIN = 0.10, SPAN = 0.80.
 * It must be powered from the Mega's 5 V, which is also the ADC reference (AVCC):
 * then supply variations cancel. 150 psi = 1034.214 kPa. */
#ifndef XDCR_P_FS
#define XDCR_P_FS 1034214.0f        /* Pa, full-scale pressure (150 psi gauge) */
#endif
#ifndef XDCR_OUT_MIN
#define XDCR_OUT_MIN 0.10f          /* output at p = 0, fraction of Vsupply */
#endif
#ifndef XDCR_OUT_SPAN
#define XDCR_OUT_SPAN 0.80f         /* output span over 0..P_FS, fraction of Vsupply */
#endif

/* ADC conversion: the ATmega2560 returns code n = floor(1024 * Vin / Vref), so the
 * centre of code n is (n + 0.5) / 1024 of Vref:
 *     p = ((adc + ADC_CODE_OFFSET) / ADC_COUNTS - XDCR_OUT_MIN) / XDCR_OUT_SPAN * XDCR_P_FS
 * ADC_COUNTS = 1023.0f, ADC_CODE_OFFSET = 0.0f gives the common Arduino form
 * p = (adc/1023 - 0.1)/0.8 * P_FS (about 0.1 % gain and half an LSB offset off). */
#ifndef ADC_COUNTS
#define ADC_COUNTS 1024.0f
#endif
#ifndef ADC_CODE_OFFSET
#define ADC_CODE_OFFSET 0.5f
#endif
/* ADC input: 0 = A0 (PF0). 0..7 = A0..A7 (the firmware supports only these). */
#ifndef ADC_CHANNEL
#define ADC_CHANNEL 0
#endif
/* Sensor-fault window, ADC codes. Outside it (wire off, short, sensor diagnostic
 * output, pressure beyond the transducer's range) a fault latches in every state: the
 * inflate valve closes and the bleed valve opens fully.
 * 41 / 983 are 4 % / 96 % of Vref, i.e. -7.5 % / +107.5 % of full scale. */
#ifndef ADC_FAULT_LO
#define ADC_FAULT_LO 41U
#endif
#ifndef ADC_FAULT_HI
#define ADC_FAULT_HI 983U
#endif

/* ----------------------------------------------------------------- safety */

/* Over-pressure: above P_LIMIT (measured) a fault latches in every state (off, on,
 * fault): the inflate valve is closed and the bleed valve opened fully until "r" is
 * accepted (only below P_LIMIT). The model is valid up to <SCENE>_P_MAX (800 kPa for
 * mpam60); the reservoir is at 1 MPa. */
#ifndef P_LIMIT
#define P_LIMIT 850000.0f           /* Pa */
#endif

/* Watchdog: an avr/wdt.h constant, WDTO_15MS (0) .. WDTO_8S (9), or -1 = off (not for a
 * rig). Started in boot_safe() before the C start-up; the main loop resets it once per
 * tick it processes, so it expires when the tick interrupt stops, interrupts stay off,
 * or the main loop hangs. The period is 2048 << n cycles of the 128 kHz watchdog
 * oscillator (nominal 16 ms for WDTO_15MS; the oscillator varies with supply and
 * temperature). The longest gap between two resets of it measured in simavr is 3.3 ms
 * (under a flood of setpoints; docs/controller.md), so 16 ms leaves a factor of 4.8
 * while bounding how long a hung CPU holds the valves.
 * After a watchdog reset the ATmega2560 keeps the watchdog running at 16 ms: the
 * bootloader must cope (Mega 2560 boards with an old stk500v2 bootloader loop in reset;
 * the pins then stay inputs and the pull-downs keep both valves closed). */
#ifndef CONTROLLER_WATCHDOG
#define CONTROLLER_WATCHDOG WDTO_15MS
#endif

/* Bleed valve at boot (boot_safe(), the first code after reset): 0 = closed, i.e. both
 * valves closed (hold), the same state as during reset and in the bootloader, when the
 * pins are inputs and the drivers' pull-downs close both valves; opening the serial port
 * resets the Mega (DTR), and a closed bleed then does not move the actuator. 1 = open
 * (vent at every reset, and the controller stays off venting until the first setpoint;
 * "x" and "r" still give hold; pair it with a pull-up on the bleed driver's input so
 * that the bleed is open during reset too). After a watchdog or brown-out reset the bleed is
 * opened whatever this says, and the fault stays latched until "r". Over-pressure is
 * checked from the first tick (about 1 ms after reset) in every state. */
#ifndef BOOT_BLEED_OPEN
#define BOOT_BLEED_OPEN 0
#endif

/* Plausibility of the pressure while inflating: if the inflate valve has been open at
 * least PLAUS_DUTY for PLAUS_WINDOW_MS and the measured pressure has not risen by
 * PLAUS_MIN_RISE over that window, the sensor (or the supply, or the inflate valve, or
 * the line to the actuator) is not what the controller thinks: fault "no_rise", vent.
 * Defaults from the plant (docs/controller.md, "Plausibility"): with supply 1 MPa, TAU
 * 50 ms, K_IN = 1, K_LEAK = 0.01 the pressure rises at least 1.33 kPa/ms at half duty
 * anywhere below P_LIMIT, i.e. 26.6 kPa in 20 ms: the threshold 10 kPa (8 ADC codes) is
 * 2.7 times below it, and a valve dead time of up to 12 ms still leaves 10.6 kPa. On a
 * rig, measure the slowest rise at PLAUS_DUTY near P_LIMIT (valve dead time included)
 * and keep PLAUS_MIN_RISE at most half of it. The window bounds how long a stuck sensor
 * lets the valve inflate. */
#ifndef PLAUS_DUTY
#define PLAUS_DUTY 0.5f             /* inflate duty at or above which the rise is checked */
#endif
#ifndef PLAUS_WINDOW_MS
#define PLAUS_WINDOW_MS 20UL        /* ms (2 .. 200 ticks) */
#endif
#ifndef PLAUS_MIN_RISE
#define PLAUS_MIN_RISE 10000.0f     /* Pa over the window */
#endif

/* --------------------------------------------------------- PI on pressure */

/* u = KP * e + I,  I += KI * e * dt  (e = p_set - p_meas in Pa, dt = 1 / CTRL_LOOP_HZ).
 * u in [-1, 1]: u > 0 opens the inflate valve with duty u, u < 0 the bleed valve with
 * duty -u. Anti-windup: conditional integration (I frozen while |e| >= PI_I_BAND,
 * i.e. during large steps, and while u is saturated and e pushes further into
 * saturation) plus the clamp |I| <= PI_I_MAX.
 * KP = 5e-6 /Pa: full duty at 200 kPa error. With the sim plant (tau 50 ms, 1 MPa
 * supply) the inflating loop's time constant is about 17 ms at 600 kPa below supply. */
#ifndef PI_KP
#define PI_KP 5.0e-6f               /* 1/Pa */
#endif
#ifndef PI_KI
#define PI_KI 1.0e-4f               /* 1/(Pa s): integral time KP/KI = 50 ms */
#endif
#ifndef PI_I_BAND
#define PI_I_BAND 20000.0f          /* Pa: integrate only while |e| < PI_I_BAND */
#endif
#ifndef PI_I_MAX
#define PI_I_MAX 0.5f               /* integrator clamp, duty */
#endif

/* ------------------------------------------------------------------ valves */

/* Timer4 fast PWM (mode 14, TOP = ICR4 = PWM_TOP, clk/1): f = 16 MHz / (PWM_TOP + 1).
 * 7999 -> 2 kHz with 8000 steps. Inflate valve: OC4A = PH3 = Mega pin 6.
 * Bleed valve: OC4B = PH4 = Mega pin 7. Duty 0 disconnects the pin from the timer
 * (driven low: no 62.5 ns spike per period). */
#ifndef PWM_TOP
#define PWM_TOP 7999U
#endif
/* Dead-band compensation of the proportional valves: a non-zero command u maps to
 * duty = MIN + (1 - MIN) * |u|. 0 = off (the simulated valves have no dead band). */
#ifndef VALVE_IN_MIN_DUTY
#define VALVE_IN_MIN_DUTY 0.0f
#endif
#ifndef VALVE_OUT_MIN_DUTY
#define VALVE_OUT_MIN_DUTY 0.0f
#endif
/* |u| below this closes both valves (no chatter around zero). 0 = off. */
#ifndef VALVE_U_NEUTRAL
#define VALVE_U_NEUTRAL 0.0f
#endif

/* --------------------------------------------- plant model (make sim only) */

/* -DPLANT_SIM replaces the ADC by a first-order pneumatic plant integrated in the
 * tick (explicit Euler, dt = 1 / CTRL_LOOP_HZ):
 *     dp/dt = (K_IN d_in (P_SUPPLY - p) - K_OUT d_out p - K_LEAK p) / TAU
 * d_in, d_out: the duties the Timer4 registers actually output. The measured value is
 * the ADC code the transducer above would give: floor(1024 * Vout / Vsupply). */
#ifndef PLANT_P_SUPPLY
#define PLANT_P_SUPPLY 1.0e6f       /* Pa, reservoir (paper: 1 MPa) */
#endif
#ifndef PLANT_TAU
#define PLANT_TAU 0.05f             /* s */
#endif
#ifndef PLANT_K_IN
#define PLANT_K_IN 1.0f
#endif
#ifndef PLANT_K_OUT
#define PLANT_K_OUT 1.0f
#endif
#ifndef PLANT_K_LEAK
#define PLANT_K_LEAK 0.01f          /* leakage, so that the integrator has work to do */
#endif
#ifndef PLANT_P0
#define PLANT_P0 0.0f               /* Pa, initial pressure */
#endif

/* Scripted setpoints of the simulation: "s <dl um>" fed through the UART receive path
 * at the given times (ms); the run ends at SIM_END_MS. Each entry: { ms, dl_um }. */
#ifndef SIM_SCRIPT
#define SIM_SCRIPT { 100U, -2000L }, { 900U, -6000L }, { 1700U, -10000L }, { 2500U, -4000L }
#endif
#ifndef SIM_END_MS
#define SIM_END_MS 3300U
#endif

#endif /* CONTROLLER_CONFIG_H */
