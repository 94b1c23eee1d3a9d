/*
 * Host test of link.c against the golden vectors shared with the Python side.
 * Built and run by `make test`; golden_vectors.h is generated from
 * protocols/golden/arduino_frames.json by gen_golden.py.
 */
#include <stdio.h>
#include <string.h>

#include "link.h"

struct golden_frame {
    const char *name;
    void (*fill)(link_frame_t *frame);
    int (*match)(const link_frame_t *frame);
    const uint8_t *wire;
    size_t wire_len;
};

struct golden_invalid {
    const char *name;
    const uint8_t *wire;
    size_t wire_len;
    const char *reason;
};

#include "golden_vectors.h"

#define COUNT(a) (sizeof(a) / sizeof((a)[0]))

static int failures;

static void fail(const char *name, const char *what)
{
    printf("FAIL %s: %s\n", name, what);
    failures++;
}

/* Feed bytes through the incremental receiver; return the number of frames completed. */
static int feed(link_rx_t *rx, const uint8_t *data, size_t len, link_frame_t *frame,
                enum link_reject *reject)
{
    int completed = 0;
    for (size_t i = 0; i < len; i++) {
        completed += link_rx_byte(rx, data[i], frame, reject);
    }
    return completed;
}

int main(void)
{
    const char *check = GOLDEN_CRC_CHECK_ASCII;
    if (link_crc16((const uint8_t *)check, strlen(check)) != GOLDEN_CRC_CHECK) {
        fail("crc16", "check value");
    }

    for (size_t i = 0; i < COUNT(golden_frames); i++) {
        const struct golden_frame *g = &golden_frames[i];
        link_frame_t frame;
        uint8_t wire[LINK_MAX_WIRE];
        g->fill(&frame);
        size_t n = link_encode(&frame, wire);
        if (n != g->wire_len || memcmp(wire, g->wire, n) != 0) {
            fail(g->name, "encode(fields) != hex");
        }
        link_frame_t decoded;
        enum link_reject reject = LINK_REJECT_NONE;
        link_rx_t rx;
        link_rx_init(&rx);
        if (feed(&rx, g->wire, g->wire_len, &decoded, &reject) != 1 || reject != LINK_REJECT_NONE) {
            fail(g->name, "decode(hex) rejected");
        } else if (!g->match(&decoded)) {
            fail(g->name, "decode(hex) != fields");
        }
    }

    for (size_t i = 0; i < COUNT(golden_invalids); i++) {
        const struct golden_invalid *g = &golden_invalids[i];
        link_frame_t decoded;
        enum link_reject reject = LINK_REJECT_NONE;
        link_rx_t rx;
        link_rx_init(&rx);
        if (feed(&rx, g->wire, g->wire_len, &decoded, &reject) != 1) {
            fail(g->name, "no frame completed");
        } else if (strcmp(link_reject_name(reject), g->reason) != 0) {
            printf("  got %s, expected %s\n", link_reject_name(reject), g->reason);
            fail(g->name, "wrong rejection reason");
        }
        /* The receiver must recover: the next valid frame decodes. */
        if (feed(&rx, golden_frames[0].wire, golden_frames[0].wire_len, &decoded, &reject) != 1
            || reject != LINK_REJECT_NONE || !golden_frames[0].match(&decoded)) {
            fail(g->name, "no recovery after the invalid frame");
        }
    }

    printf("%zu valid and %zu invalid golden vectors: %s\n", COUNT(golden_frames),
           COUNT(golden_invalids), failures ? "FAILED" : "ok");
    return failures ? 1 : 0;
}
