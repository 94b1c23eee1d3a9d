/*
 * Arduino link protocol of convoy-runtime: frames, COBS, CRC-16/CCITT-FALSE.
 *
 * Pure C99 with no AVR dependency, so the same file is built into the firmware and into the
 * host test (make test) that checks it against protocols/golden/arduino_frames.json.
 * Byte-level specification: docs/arduino-link.md.
 *
 * Wire: COBS([type u8][seq u8][payload][crc16 LE]) 0x00. The CRC covers type, seq and
 * payload; all fields are little-endian.
 */
#ifndef CONVOY_LINK_H
#define CONVOY_LINK_H

#include <stddef.h>
#include <stdint.h>

#define LINK_PROTOCOL_VERSION 1
#define LINK_MAX_TTL_MS 300u
#define LINK_MAX_RAW 32u                      /* type + seq + payload + crc */
#define LINK_MAX_ENCODED (LINK_MAX_RAW + 1u)  /* COBS adds one byte below 254 */
#define LINK_MAX_WIRE (LINK_MAX_ENCODED + 1u) /* plus the 0x00 delimiter */

enum link_type {
    LINK_SET_WHEELS = 0x01,
    LINK_SET_PARAMS = 0x02,
    LINK_ARM = 0x03,
    LINK_ESTOP = 0x04,
    LINK_PING = 0x05,
#ifdef CONVOY_TEST_HOOKS
    LINK_TEST_HANG = 0x7F, /* test builds only: hang the main loop (watchdog test) */
#endif
    LINK_HELLO = 0x81,
    LINK_TELEMETRY = 0x82,
    LINK_ACK = 0x83,
    LINK_NACK = 0x84
};

/* HELLO reset_flags: the AVR's MCUSR bits. */
enum link_reset_cause {
    LINK_RESET_POWER_ON = 0x01,
    LINK_RESET_EXTERNAL = 0x02,
    LINK_RESET_BROWN_OUT = 0x04,
    LINK_RESET_WATCHDOG = 0x08
};

/* TELEMETRY flags. */
enum link_flag {
    LINK_FLAG_ARMED = 0x01,
    LINK_FLAG_WATCHDOG_TRIPPED = 0x02,
    LINK_FLAG_ESTOP_LATCHED = 0x04,
    LINK_FLAG_SATURATED = 0x08,
    LINK_FLAG_HW_WATCHDOG_RESET = 0x10
};

/* ACK / NACK status. */
enum link_status {
    LINK_STATUS_OK = 0,
    LINK_STATUS_UNKNOWN_TYPE = 1,
    LINK_STATUS_BAD_LENGTH = 2,
    LINK_STATUS_BAD_VALUE = 3,
    LINK_STATUS_NOT_ARMED = 4,
    LINK_STATUS_ESTOP_LATCHED = 5
};

/* Why a received frame was discarded; names match protocols.arduino_link's reasons. */
enum link_reject {
    LINK_REJECT_NONE = 0,
    LINK_REJECT_COBS,
    LINK_REJECT_TRUNCATED,
    LINK_REJECT_CRC,
    LINK_REJECT_UNKNOWN_TYPE,
    LINK_REJECT_LENGTH,
    LINK_REJECT_OVERSIZED
};

typedef struct {
    int16_t left_mradps;  /* wheel setpoint, mrad/s, forward positive */
    int16_t right_mradps;
    uint16_t ttl_ms;      /* 0: the watchdog period; capped at 300 */
} link_set_wheels_t;

typedef struct {
    uint16_t ticks_per_rev; /* encoder counts per wheel revolution */
    uint16_t kp_q8;         /* gains, unsigned Q8.8, PWM counts per rad/s (etc.) */
    uint16_t ki_q8;
    uint16_t kd_q8;
    uint16_t kff_q8;
    uint16_t watchdog_ms;   /* motor watchdog, clamped to 1..300 */
} link_set_params_t;

typedef struct {
    uint8_t protocol_version;
    uint8_t fw_major;
    uint8_t fw_minor;
    uint8_t fw_patch;
    uint8_t reset_flags;    /* enum link_reset_cause bits */
} link_hello_t;

typedef struct {
    uint32_t millis_ms;     /* board time since boot */
    int32_t left_count;     /* cumulative encoder counts since boot */
    int32_t right_count;
    int16_t left_pwm;       /* -255..255 */
    int16_t right_pwm;
    uint8_t flags;          /* enum link_flag bits */
} link_telemetry_t;

typedef struct {
    uint8_t acked_seq;
    uint8_t status;         /* enum link_status */
} link_ack_t;

typedef struct {
    uint8_t type;           /* enum link_type */
    uint8_t seq;
    union {
        link_set_wheels_t set_wheels;
        link_set_params_t set_params;
        link_hello_t hello;
        link_telemetry_t telemetry;
        link_ack_t ack;
        link_ack_t nack;
    } u;
} link_frame_t;

/* Incremental receiver: collects bytes up to each 0x00 delimiter. */
typedef struct {
    uint8_t buf[LINK_MAX_ENCODED];
    uint8_t len;
    uint8_t overflow;
} link_rx_t;

/* CRC-16/CCITT-FALSE: poly 0x1021, init 0xFFFF, not reflected, no final xor. */
uint16_t link_crc16(const uint8_t *data, size_t len);

/* COBS-encode len bytes into out (room for len + len / 254 + 1); returns the length. */
size_t link_cobs_encode(const uint8_t *in, size_t len, uint8_t *out);

/* COBS-decode; returns 0 and sets *out_len, or -1 on a malformed block. */
int link_cobs_decode(const uint8_t *in, size_t len, uint8_t *out, size_t *out_len);

/* Payload length of a frame type, or -1 for an unknown type. */
int link_payload_len(uint8_t type);

/* Encode a frame into out[LINK_MAX_WIRE], delimiter included; returns the length, 0 if the
 * type is unknown. */
size_t link_encode(const link_frame_t *frame, uint8_t *out);

/* Decode one COBS-encoded frame (without its delimiter). */
enum link_reject link_decode(const uint8_t *encoded, size_t len, link_frame_t *frame);

void link_rx_init(link_rx_t *rx);

/* Feed one byte. Returns 1 when a delimiter completed a non-empty frame: *reject tells
 * whether *frame is valid (LINK_REJECT_NONE) or why it was discarded. Returns 0 otherwise. */
int link_rx_byte(link_rx_t *rx, uint8_t byte, link_frame_t *frame, enum link_reject *reject);

/* The reason's name as used by the Python side ("crc", "cobs", ...). */
const char *link_reject_name(enum link_reject reject);

#endif
