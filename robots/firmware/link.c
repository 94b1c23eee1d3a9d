/* Arduino link protocol; see link.h and docs/arduino-link.md. */
#include "link.h"

#include <string.h>

uint16_t link_crc16(const uint8_t *data, size_t len)
{
    uint16_t crc = 0xFFFFu;
    for (size_t i = 0; i < len; i++) {
        crc ^= (uint16_t)data[i] << 8;
        for (uint8_t bit = 0; bit < 8; bit++) {
            crc = (crc & 0x8000u) ? (uint16_t)((crc << 1) ^ 0x1021u) : (uint16_t)(crc << 1);
        }
    }
    return crc;
}

size_t link_cobs_encode(const uint8_t *in, size_t len, uint8_t *out)
{
    size_t code_at = 0;
    size_t o = 1;
    uint8_t code = 1;
    for (size_t i = 0; i < len; i++) {
        if (in[i] == 0) {
            out[code_at] = code;
            code_at = o++;
            code = 1;
        } else {
            out[o++] = in[i];
            if (++code == 0xFF) {
                out[code_at] = code;
                code_at = o++;
                code = 1;
            }
        }
    }
    out[code_at] = code;
    return o;
}

int link_cobs_decode(const uint8_t *in, size_t len, uint8_t *out, size_t *out_len)
{
    size_t i = 0;
    size_t o = 0;
    while (i < len) {
        uint8_t code = in[i];
        if (code == 0 || i + code > len) {
            return -1;
        }
        for (size_t k = i + 1; k < i + code; k++) {
            if (in[k] == 0) {
                return -1;
            }
            out[o++] = in[k];
        }
        i += code;
        if (code != 0xFF && i < len) {
            out[o++] = 0;
        }
    }
    *out_len = o;
    return 0;
}

int link_payload_len(uint8_t type)
{
    switch (type) {
    case LINK_SET_WHEELS: return 6;
    case LINK_SET_PARAMS: return 12;
    case LINK_ARM:
    case LINK_ESTOP:
    case LINK_PING: return 0;
#ifdef CONVOY_TEST_HOOKS
    case LINK_TEST_HANG: return 0;
#endif
    case LINK_HELLO: return 5;
    case LINK_TELEMETRY: return 17;
    case LINK_ACK:
    case LINK_NACK: return 2;
    default: return -1;
    }
}

/* Little-endian field access, independent of the host's byte order. */
static uint8_t *put16(uint8_t *p, uint16_t v)
{
    p[0] = (uint8_t)v;
    p[1] = (uint8_t)(v >> 8);
    return p + 2;
}

static uint8_t *put32(uint8_t *p, uint32_t v)
{
    p = put16(p, (uint16_t)v);
    return put16(p, (uint16_t)(v >> 16));
}

static uint16_t get16(const uint8_t *p)
{
    return (uint16_t)(p[0] | ((uint16_t)p[1] << 8));
}

static uint32_t get32(const uint8_t *p)
{
    return (uint32_t)get16(p) | ((uint32_t)get16(p + 2) << 16);
}

size_t link_encode(const link_frame_t *f, uint8_t *out)
{
    uint8_t raw[LINK_MAX_RAW];
    uint8_t *p = raw + 2;
    raw[0] = f->type;
    raw[1] = f->seq;
    switch (f->type) {
    case LINK_SET_WHEELS:
        p = put16(p, (uint16_t)f->u.set_wheels.left_mradps);
        p = put16(p, (uint16_t)f->u.set_wheels.right_mradps);
        p = put16(p, f->u.set_wheels.ttl_ms);
        break;
    case LINK_SET_PARAMS:
        p = put16(p, f->u.set_params.ticks_per_rev);
        p = put16(p, f->u.set_params.kp_q8);
        p = put16(p, f->u.set_params.ki_q8);
        p = put16(p, f->u.set_params.kd_q8);
        p = put16(p, f->u.set_params.kff_q8);
        p = put16(p, f->u.set_params.watchdog_ms);
        break;
    case LINK_ARM:
    case LINK_ESTOP:
    case LINK_PING:
        break;
    case LINK_HELLO:
        *p++ = f->u.hello.protocol_version;
        *p++ = f->u.hello.fw_major;
        *p++ = f->u.hello.fw_minor;
        *p++ = f->u.hello.fw_patch;
        *p++ = f->u.hello.reset_flags;
        break;
    case LINK_TELEMETRY:
        p = put32(p, f->u.telemetry.millis_ms);
        p = put32(p, (uint32_t)f->u.telemetry.left_count);
        p = put32(p, (uint32_t)f->u.telemetry.right_count);
        p = put16(p, (uint16_t)f->u.telemetry.left_pwm);
        p = put16(p, (uint16_t)f->u.telemetry.right_pwm);
        *p++ = f->u.telemetry.flags;
        break;
    case LINK_ACK:
    case LINK_NACK:
        *p++ = f->u.ack.acked_seq;
        *p++ = f->u.ack.status;
        break;
    default:
        return 0;
    }
    p = put16(p, link_crc16(raw, (size_t)(p - raw)));
    size_t n = link_cobs_encode(raw, (size_t)(p - raw), out);
    out[n++] = 0;
    return n;
}

enum link_reject link_decode(const uint8_t *encoded, size_t len, link_frame_t *f)
{
    uint8_t raw[LINK_MAX_RAW];
    size_t n;
    if (len > LINK_MAX_ENCODED) {
        return LINK_REJECT_OVERSIZED;
    }
    if (link_cobs_decode(encoded, len, raw, &n) != 0) {
        return LINK_REJECT_COBS;
    }
    if (n < 4) {
        return LINK_REJECT_TRUNCATED;
    }
    if (get16(raw + n - 2) != link_crc16(raw, n - 2)) {
        return LINK_REJECT_CRC;
    }
    int expected = link_payload_len(raw[0]);
    if (expected < 0) {
        return LINK_REJECT_UNKNOWN_TYPE;
    }
    if ((size_t)expected != n - 4) {
        return LINK_REJECT_LENGTH;
    }
    const uint8_t *p = raw + 2;
    memset(f, 0, sizeof *f);
    f->type = raw[0];
    f->seq = raw[1];
    switch (f->type) {
    case LINK_SET_WHEELS:
        f->u.set_wheels.left_mradps = (int16_t)get16(p);
        f->u.set_wheels.right_mradps = (int16_t)get16(p + 2);
        f->u.set_wheels.ttl_ms = get16(p + 4);
        break;
    case LINK_SET_PARAMS:
        f->u.set_params.ticks_per_rev = get16(p);
        f->u.set_params.kp_q8 = get16(p + 2);
        f->u.set_params.ki_q8 = get16(p + 4);
        f->u.set_params.kd_q8 = get16(p + 6);
        f->u.set_params.kff_q8 = get16(p + 8);
        f->u.set_params.watchdog_ms = get16(p + 10);
        break;
    case LINK_HELLO:
        f->u.hello.protocol_version = p[0];
        f->u.hello.fw_major = p[1];
        f->u.hello.fw_minor = p[2];
        f->u.hello.fw_patch = p[3];
        f->u.hello.reset_flags = p[4];
        break;
    case LINK_TELEMETRY:
        f->u.telemetry.millis_ms = get32(p);
        f->u.telemetry.left_count = (int32_t)get32(p + 4);
        f->u.telemetry.right_count = (int32_t)get32(p + 8);
        f->u.telemetry.left_pwm = (int16_t)get16(p + 12);
        f->u.telemetry.right_pwm = (int16_t)get16(p + 14);
        f->u.telemetry.flags = p[16];
        break;
    case LINK_ACK:
    case LINK_NACK:
        f->u.ack.acked_seq = p[0];
        f->u.ack.status = p[1];
        break;
    default: /* ARM, ESTOP, PING: no payload */
        break;
    }
    return LINK_REJECT_NONE;
}

void link_rx_init(link_rx_t *rx)
{
    rx->len = 0;
    rx->overflow = 0;
}

int link_rx_byte(link_rx_t *rx, uint8_t byte, link_frame_t *frame, enum link_reject *reject)
{
    if (byte != 0) {
        if (rx->len < LINK_MAX_ENCODED) {
            rx->buf[rx->len++] = byte;
        } else {
            rx->overflow = 1;
        }
        return 0;
    }
    if (rx->overflow) {
        *reject = LINK_REJECT_OVERSIZED;
    } else if (rx->len == 0) {
        return 0; /* an empty frame only flushes the line */
    } else {
        *reject = link_decode(rx->buf, rx->len, frame);
    }
    link_rx_init(rx);
    return 1;
}

const char *link_reject_name(enum link_reject reject)
{
    switch (reject) {
    case LINK_REJECT_NONE: return "none";
    case LINK_REJECT_COBS: return "cobs";
    case LINK_REJECT_TRUNCATED: return "truncated";
    case LINK_REJECT_CRC: return "crc";
    case LINK_REJECT_UNKNOWN_TYPE: return "unknown_type";
    case LINK_REJECT_LENGTH: return "length";
    case LINK_REJECT_OVERSIZED: return "oversized";
    default: return "unknown";
    }
}
