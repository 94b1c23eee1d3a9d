/*
 * convoy-runtime firmware for an Arduino Uno (ATmega328P, 16 MHz), plain avr-libc.
 *
 * Two quadrature encoders on INT0/INT1, a 100 Hz wheel-speed PID driving two H-bridge
 * channels, the serial link of link.h at 115200 baud, a motor watchdog latched until ARM,
 * the AVR hardware watchdog, HELLO on every boot and TELEMETRY at 50 Hz.
 * Pins and behaviour: README.md; protocol: docs/arduino-link.md.
 */
#include <avr/interrupt.h>
#include <avr/io.h>
#include <avr/sleep.h>
#include <avr/wdt.h>
#include <util/atomic.h>

#include "link.h"

#define FW_MAJOR 0
#define FW_MINOR 1
#define FW_PATCH 0

#define BAUD 115200UL
#define CONTROL_PERIOD_MS 10u   /* PID rate 100 Hz */
#define TELEMETRY_PERIOD_MS 20u /* 50 Hz */
#define PWM_TOP 799u            /* Timer1 fast PWM at 16 MHz / 800 = 20 kHz */
#define PWM_MAX 255
#define DEFAULT_TICKS_PER_REV 1440u
#define DEFAULT_WATCHDOG_MS LINK_MAX_TTL_MS

/* Encoder sign: the right wheel is mounted mirrored, so its A/B phase is reversed. */
#define LEFT_ENCODER_SIGN 1
#define RIGHT_ENCODER_SIGN (-1)

/* -- reset cause ---------------------------------------------------------------------- */

/* Optiboot clears MCUSR before starting the sketch and (from version 5) hands its value
 * over in r2; read both before anything else runs, and stop a watchdog left running by a
 * watchdog reset, which would otherwise reset the board again within 15 ms. */
static uint8_t reset_flags __attribute__((section(".noinit")));

void early_init(void) __attribute__((naked, used, section(".init3")));
void early_init(void)
{
    uint8_t from_bootloader;
    __asm__ __volatile__("mov %0, r2" : "=r"(from_bootloader));
    uint8_t mcusr = MCUSR;
    MCUSR = 0;
    wdt_disable();
    reset_flags = (uint8_t)((mcusr ? mcusr : from_bootloader) & 0x0Fu);
}

/* -- time ----------------------------------------------------------------------------- */

static volatile uint32_t millis_ms;

ISR(TIMER2_COMPA_vect)
{
    millis_ms++;
}

static uint32_t now_ms(void)
{
    uint32_t t;
    ATOMIC_BLOCK(ATOMIC_RESTORESTATE) { t = millis_ms; }
    return t;
}

/* -- encoders: channel A on INT0 (D2) / INT1 (D3), channel B on D4 / D5 ----------------- */

static volatile int32_t left_count;
static volatile int32_t right_count;

ISR(INT0_vect)
{
    uint8_t pins = PIND;
    uint8_t a = (pins >> PD2) & 1u;
    uint8_t b = (pins >> PD4) & 1u;
    left_count += (a == b) ? -LEFT_ENCODER_SIGN : LEFT_ENCODER_SIGN;
}

ISR(INT1_vect)
{
    uint8_t pins = PIND;
    uint8_t a = (pins >> PD3) & 1u;
    uint8_t b = (pins >> PD5) & 1u;
    right_count += (a == b) ? -RIGHT_ENCODER_SIGN : RIGHT_ENCODER_SIGN;
}

/* -- UART with interrupt-driven ring buffers ------------------------------------------- */

#define RX_SIZE 64u
#define TX_SIZE 128u
static volatile uint8_t rx_buf[RX_SIZE];
static volatile uint8_t rx_head, rx_tail;
static volatile uint8_t tx_buf[TX_SIZE];
static volatile uint8_t tx_head, tx_tail;

ISR(USART_RX_vect)
{
    uint8_t byte = UDR0;
    uint8_t next = (uint8_t)((rx_head + 1u) % RX_SIZE);
    if (next != rx_tail) { /* on overflow the byte is lost; the CRC catches the damage */
        rx_buf[rx_head] = byte;
        rx_head = next;
    }
}

ISR(USART_UDRE_vect)
{
    if (tx_head == tx_tail) {
        UCSR0B &= (uint8_t)~_BV(UDRIE0);
        return;
    }
    UDR0 = tx_buf[tx_tail];
    tx_tail = (uint8_t)((tx_tail + 1u) % TX_SIZE);
}

static void uart_init(void)
{
    UCSR0A = _BV(U2X0);
    uint16_t ubrr = (uint16_t)((F_CPU / (8UL * BAUD)) - 1UL);
    UBRR0H = (uint8_t)(ubrr >> 8);
    UBRR0L = (uint8_t)ubrr;
    UCSR0C = _BV(UCSZ01) | _BV(UCSZ00); /* 8N1 */
    UCSR0B = _BV(RXEN0) | _BV(TXEN0) | _BV(RXCIE0);
}

static int uart_read(uint8_t *byte)
{
    int got = 0;
    ATOMIC_BLOCK(ATOMIC_RESTORESTATE)
    {
        if (rx_head != rx_tail) {
            *byte = rx_buf[rx_tail];
            rx_tail = (uint8_t)((rx_tail + 1u) % RX_SIZE);
            got = 1;
        }
    }
    return got;
}

static void uart_write(const uint8_t *data, size_t len)
{
    for (size_t i = 0; i < len; i++) {
        uint8_t next = (uint8_t)((tx_head + 1u) % TX_SIZE);
        while (next == tx_tail) {
            /* Full: the UDRE interrupt drains a byte every 87 us at 115200 baud. */
        }
        tx_buf[tx_head] = data[i];
        tx_head = next;
        UCSR0B |= _BV(UDRIE0);
    }
}

/* -- motors: PWM D9 (OC1A) / D10 (OC1B); direction D7+D8 (left), D11+D12 (right) -------- */

static void motors_init(void)
{
    DDRB |= _BV(PB0) | _BV(PB1) | _BV(PB2) | _BV(PB3) | _BV(PB4) | _BV(PB5);
    DDRD |= _BV(PD7);
    TCCR1A = _BV(COM1A1) | _BV(COM1B1) | _BV(WGM11);
    TCCR1B = _BV(WGM13) | _BV(WGM12) | _BV(CS10);
    ICR1 = PWM_TOP;
    OCR1A = 0;
    OCR1B = 0;
}

static void motor_left(int16_t pwm)
{
    if (pwm > 0) { PORTD |= _BV(PD7); PORTB &= (uint8_t)~_BV(PB0); }
    else if (pwm < 0) { PORTD &= (uint8_t)~_BV(PD7); PORTB |= _BV(PB0); }
    else { PORTD &= (uint8_t)~_BV(PD7); PORTB &= (uint8_t)~_BV(PB0); }
    uint16_t duty = (uint16_t)(pwm < 0 ? -pwm : pwm);
    OCR1A = (uint16_t)((uint32_t)duty * PWM_TOP / PWM_MAX);
}

static void motor_right(int16_t pwm)
{
    if (pwm > 0) { PORTB |= _BV(PB3); PORTB &= (uint8_t)~_BV(PB4); }
    else if (pwm < 0) { PORTB &= (uint8_t)~_BV(PB3); PORTB |= _BV(PB4); }
    else { PORTB &= (uint8_t)~(_BV(PB3) | _BV(PB4)); }
    uint16_t duty = (uint16_t)(pwm < 0 ? -pwm : pwm);
    OCR1B = (uint16_t)((uint32_t)duty * PWM_TOP / PWM_MAX);
}

/* -- state ------------------------------------------------------------------------------ */

struct wheel {
    int16_t setpoint_mradps;
    int32_t last_count;
    float speed_radps; /* low-pass filtered measurement */
    float integral_rad;
    float prev_error_radps;
    int16_t pwm;
    uint8_t saturated;
};

static struct wheel left, right;
static link_set_params_t params;
static uint8_t armed, estop_latched, watchdog_tripped;
static uint32_t command_at_ms;
static uint16_t command_ttl_ms;
static uint8_t tx_seq;

/* Frames dropped by the receiver, per enum link_reject reason (saturating). Nothing reads
 * them on the board; they are where a debugger (or the simulator's bridge) looks. */
uint8_t link_rejected[LINK_REJECT_OVERSIZED + 1];

static void stop_motors(void)
{
    left.setpoint_mradps = right.setpoint_mradps = 0;
    left.pwm = right.pwm = 0;
    left.integral_rad = right.integral_rad = 0.0f;
    motor_left(0);
    motor_right(0);
}

static void send(link_frame_t *frame)
{
    uint8_t wire[LINK_MAX_WIRE];
    frame->seq = tx_seq++;
    uart_write(wire, link_encode(frame, wire));
}

static void reply(uint8_t seq, uint8_t status)
{
    link_frame_t f;
    f.type = status == LINK_STATUS_OK ? LINK_ACK : LINK_NACK;
    f.u.ack.acked_seq = seq;
    f.u.ack.status = status;
    send(&f);
}

static void handle(const link_frame_t *f, uint32_t now)
{
    uint8_t status = LINK_STATUS_OK;
    switch (f->type) {
    case LINK_SET_WHEELS:
        if (estop_latched) {
            status = LINK_STATUS_ESTOP_LATCHED;
        } else if (!armed) {
            status = LINK_STATUS_NOT_ARMED;
        } else {
            uint16_t ttl = f->u.set_wheels.ttl_ms ? f->u.set_wheels.ttl_ms : params.watchdog_ms;
            command_ttl_ms = ttl < params.watchdog_ms ? ttl : params.watchdog_ms;
            command_at_ms = now;
            left.setpoint_mradps = f->u.set_wheels.left_mradps;
            right.setpoint_mradps = f->u.set_wheels.right_mradps;
        }
        break;
    case LINK_SET_PARAMS:
        if (f->u.set_params.ticks_per_rev == 0 || f->u.set_params.watchdog_ms == 0) {
            status = LINK_STATUS_BAD_VALUE;
        } else {
            params = f->u.set_params;
            if (params.watchdog_ms > LINK_MAX_TTL_MS) {
                params.watchdog_ms = LINK_MAX_TTL_MS;
            }
            left.integral_rad = right.integral_rad = 0.0f;
        }
        break;
    case LINK_ARM:
        stop_motors();
        armed = 1;
        estop_latched = 0;
        watchdog_tripped = 0;
        command_at_ms = now;
        command_ttl_ms = params.watchdog_ms;
        break;
    case LINK_ESTOP:
        stop_motors();
        armed = 0;
        estop_latched = 1;
        break;
    case LINK_PING:
        break;
#ifdef CONVOY_TEST_HOOKS
    case LINK_TEST_HANG:
        /* Test builds only: the main loop hangs here and stops feeding the watchdog. */
        for (;;) {
        }
#endif
    default: /* board→host types are not commands */
        status = LINK_STATUS_UNKNOWN_TYPE;
        break;
    }
    reply(f->seq, status);
}

static void control_wheel(struct wheel *w, int32_t count, float rad_per_tick)
{
    const float dt_s = CONTROL_PERIOD_MS / 1000.0f;
    int32_t delta = count - w->last_count;
    w->last_count = count;
    /* One encoder count per 10 ms is a large step in speed: filter the measurement. */
    w->speed_radps += 0.3f * ((float)delta * rad_per_tick / dt_s - w->speed_radps);
    w->saturated = 0;
    if (!armed || w->setpoint_mradps == 0) {
        w->pwm = 0;
        w->integral_rad = 0.0f;
        w->prev_error_radps = 0.0f;
        return;
    }
    float setpoint = (float)w->setpoint_mradps / 1000.0f;
    float error = setpoint - w->speed_radps;
    float derivative = (error - w->prev_error_radps) / dt_s;
    w->prev_error_radps = error;
    float u = ((float)params.kff_q8 * setpoint + (float)params.kp_q8 * error
               + (float)params.ki_q8 * w->integral_rad + (float)params.kd_q8 * derivative)
              / 256.0f;
    if (u > PWM_MAX) {
        u = PWM_MAX;
        w->saturated = 1;
    } else if (u < -PWM_MAX) {
        u = -PWM_MAX;
        w->saturated = 1;
    } else {
        /* Integrate only while not saturated: no wind-up. */
        w->integral_rad += error * dt_s;
    }
    w->pwm = (int16_t)u;
}

static void control_step(void)
{
    int32_t l, r;
    ATOMIC_BLOCK(ATOMIC_RESTORESTATE)
    {
        l = left_count;
        r = right_count;
    }
    float rad_per_tick = 6.2831853f / (float)params.ticks_per_rev;
    control_wheel(&left, l, rad_per_tick);
    control_wheel(&right, r, rad_per_tick);
    motor_left(left.pwm);
    motor_right(right.pwm);
}

static void send_telemetry(uint32_t now)
{
    link_frame_t f;
    f.type = LINK_TELEMETRY;
    f.u.telemetry.millis_ms = now;
    ATOMIC_BLOCK(ATOMIC_RESTORESTATE)
    {
        f.u.telemetry.left_count = left_count;
        f.u.telemetry.right_count = right_count;
    }
    f.u.telemetry.left_pwm = left.pwm;
    f.u.telemetry.right_pwm = right.pwm;
    uint8_t flags = 0;
    if (armed) flags |= LINK_FLAG_ARMED;
    if (watchdog_tripped) flags |= LINK_FLAG_WATCHDOG_TRIPPED;
    if (estop_latched) flags |= LINK_FLAG_ESTOP_LATCHED;
    if (left.saturated || right.saturated) flags |= LINK_FLAG_SATURATED;
    if (reset_flags & LINK_RESET_WATCHDOG) flags |= LINK_FLAG_HW_WATCHDOG_RESET;
    f.u.telemetry.flags = flags;
    send(&f);
}

int main(void)
{
    params.ticks_per_rev = DEFAULT_TICKS_PER_REV;
    params.watchdog_ms = DEFAULT_WATCHDOG_MS;

    motors_init();
    stop_motors();
    /* Encoder inputs with pull-ups; interrupt on any edge of channel A. */
    DDRD &= (uint8_t)~(_BV(PD2) | _BV(PD3) | _BV(PD4) | _BV(PD5));
    PORTD |= _BV(PD2) | _BV(PD3) | _BV(PD4) | _BV(PD5);
    EICRA = _BV(ISC00) | _BV(ISC10);
    EIMSK = _BV(INT0) | _BV(INT1);
    /* Timer2: CTC at 1 kHz (16 MHz / 64 / 250). */
    TCCR2A = _BV(WGM21);
    TCCR2B = _BV(CS22);
    OCR2A = 249;
    TIMSK2 = _BV(OCIE2A);
    uart_init();
    set_sleep_mode(SLEEP_MODE_IDLE); /* timers and the UART keep running */
    /* Hardware watchdog: a main loop stuck for 120 ms resets the board (motors off). */
    wdt_enable(WDTO_120MS);
    sei();

    link_frame_t hello;
    hello.type = LINK_HELLO;
    hello.u.hello.protocol_version = LINK_PROTOCOL_VERSION;
    hello.u.hello.fw_major = FW_MAJOR;
    hello.u.hello.fw_minor = FW_MINOR;
    hello.u.hello.fw_patch = FW_PATCH;
    hello.u.hello.reset_flags = reset_flags;
    /* A reset can cut a frame short on the line (the UART stops mid-frame); a delimiter
     * first ends that fragment, so the host's receiver drops it alone and not the HELLO. */
    static const uint8_t delimiter = 0;
    uart_write(&delimiter, 1);
    send(&hello);

    link_rx_t rx;
    link_rx_init(&rx);
    uint32_t control_at = now_ms();
    uint32_t telemetry_at = control_at;
    for (;;) {
        wdt_reset();
        uint32_t now = now_ms();
        uint8_t byte;
        while (uart_read(&byte)) {
            link_frame_t frame;
            enum link_reject reject;
            if (link_rx_byte(&rx, byte, &frame, &reject)) {
                if (reject == LINK_REJECT_NONE) {
                    handle(&frame, now);
                } else if (link_rejected[reject] != 0xFFu) {
                    link_rejected[reject]++;
                }
            }
        }
        if (armed && (uint32_t)(now - command_at_ms) >= command_ttl_ms) {
            stop_motors();
            armed = 0;
            watchdog_tripped = 1;
        }
        if ((uint32_t)(now - control_at) >= CONTROL_PERIOD_MS) {
            control_at += CONTROL_PERIOD_MS;
            control_step();
        }
        if ((uint32_t)(now - telemetry_at) >= TELEMETRY_PERIOD_MS) {
            telemetry_at += TELEMETRY_PERIOD_MS;
            send_telemetry(now);
        }
        if (armed) PORTB |= _BV(PB5); else PORTB &= (uint8_t)~_BV(PB5);
        /* Nothing to do until the next interrupt (the 1 kHz tick at the latest): idle. The
         * check and the sleep are atomic (SEI delays interrupts by one instruction), so a
         * byte received after the read loop wakes the board instead of waiting a tick. */
        cli();
        if (rx_head == rx_tail) {
            sleep_enable();
            sei();
            sleep_cpu();
            sleep_disable();
        } else {
            sei();
        }
    }
}
