/*
 * board_bridge: runs the convoy firmware ELF in simavr as the Arduino Uno of one simulated
 * robot, paced to real time, and talks to the world simulator over one stream socket.
 *
 *   board_bridge --elf build/convoy_firmware.elf --fd 3 --ticks-per-rev 1440
 *
 * What it models (the Uno and its wiring, README.md "Pins"):
 *   - UART0 (D0/D1): bytes from the world are fed to the AVR's receiver one every byte time
 *     of the link's baud rate (10 bits at 115200); bytes the AVR sends go back to the world,
 *     stamped with the AVR cycle they left at.
 *   - Motors: Timer1's compare registers (OCR1A on D9, OCR1B on D10, TOP in ICR1) and the
 *     H-bridge direction pins (D7/D8 left, D11/D12 right) give each wheel's signed duty, as an
 *     L298N or TB6612 would apply it: IN1 high / IN2 low forward, the reverse backwards,
 *     anything else no drive. A pin counts only while it is an output (DDR bit set): after a
 *     reset the pins are inputs and the motors are off.
 *   - Encoders: the world sends each wheel's angle; the bridge emits the quadrature edges of
 *     channel A on INT0/INT1 (D2/D3) and channel B on D4/D5, spread evenly over the time to
 *     the next update, ticks_per_rev A edges per revolution (the firmware counts both edges
 *     of A). The right wheel is mounted mirrored, so its phase runs backwards.
 *   - Reset: a reset order (the DTR line, a power cycle, a fault) resets the AVR with the
 *     given MCUSR cause and holds it for the bootloader's wait before the firmware starts;
 *     the hardware watchdog resets it through simavr's own watchdog model (WDRF set).
 *   - Time: AVR cycles are paced to CLOCK_MONOTONIC at the MCU's frequency; when the host
 *     cannot keep up the bridge runs flat out to catch up and reports how far behind it is.
 *
 * The socket carries messages [type u8][length u16 LE][payload], both ways (see
 * convoy_runtime/tools/sim/firmware_board.py, which is the other end).
 */
#define _GNU_SOURCE
#include <errno.h>
#include <math.h>
#include <arpa/inet.h>
#include <fcntl.h>
#include <netinet/in.h>
#include <netinet/tcp.h>
#include <poll.h>
#include <sys/socket.h>
#include <signal.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <time.h>
#include <unistd.h>

#include <simavr/avr_extint.h>
#include <simavr/avr_ioport.h>
#include <simavr/avr_uart.h>
#include <simavr/sim_avr.h>
#include <simavr/sim_elf.h>

/* ATmega328P data-space addresses (datasheet, register summary). */
#define R_PIND 0x29
#define R_DDRB 0x24
#define R_PORTB 0x25
#define R_DDRD 0x2A
#define R_PORTD 0x2B
#define R_MCUSR 0x54
#define R_TCCR1A 0x80
#define R_ICR1L 0x86
#define R_OCR1AL 0x88
#define R_OCR1BL 0x8A
#define COM1A1 7
#define COM1B1 5

/* world -> bridge */
#define M_UART_IN 'U'   /* bytes for the AVR's receiver */
#define M_ENCODER 'E'   /* f64 left angle rad, f64 right angle rad, f32 seconds to the next */
#define M_RESET 'R'     /* u8 MCUSR cause bits, u32 bootloader wait ms */
#define M_POWER_OFF 'P' /* the board loses power until the next reset */
#define M_PEEK 'K'      /* u16 data address, u8 length: answered by M_PEEKED */
#define M_PROFILE 'G'   /* answered by M_PROFILED */
#define M_QUIT 'Q'
#define M_LISTEN 'L'    /* u16 port, u32 bootloader wait ms, host (IPv4 text): serve the port */
#define M_UNLISTEN 'X'  /* close the port and its client (the device is gone) */
#define M_DROP 'D'      /* close the client's connection (the cable pulled) */
/* bridge -> world */
#define M_READY 'Y'     /* u32 frequency Hz */
#define M_UART_OUT 'u'  /* u64 cycle of the first byte, then the bytes */
#define M_STATE 's'     /* see send_state() */
#define M_BOOT 'b'      /* u64 cycle, u8 MCUSR at the firmware's start */
#define M_PEEKED 'k'    /* u16 address, bytes */
#define M_PROFILED 'g'  /* see send_profile() */
#define M_LISTENING 'l' /* i32 the port bound, or -errno */
#define M_UNLISTENED 'x'
#define M_DROPPED 'd'   /* u8 whether a client was connected */
#define M_CLIENT 'c'    /* u32 connections so far, u8 connected now */

#define MAX_MSG 4096
#define SLICE_US 500u      /* AVR time run between two looks at the socket */
#define STATE_PERIOD_US 10000u

static avr_t *avr;
static int sock = -1;
static uint32_t freq = 16000000u;
static uint32_t ticks_per_rev = 1440u;
static double baud = 115200.0;
static int profile = 0;
static volatile sig_atomic_t stopping = 0;

/* AVR time: cycles run since the bridge started, across resets (simavr zeroes avr->cycle). */
static uint64_t total_cycles;
static uint64_t wall_origin_ns;

/* reset / power */
static int powered = 1;
static uint64_t held_until; /* total_cycles (bootloader wait: the AVR is held in reset) */
static uint8_t pending_mcusr;
static uint32_t boots, watchdog_resets;
static uint8_t wdrf_seen;

/* UART */
static uint8_t rx_queue[MAX_MSG * 4];
static size_t rx_head, rx_len;
static uint64_t rx_byte_cycles;
static int uart_xoff;
static uint8_t tx_buf[MAX_MSG];
static size_t tx_len;
static uint64_t tx_first_cycle;
static uint64_t bytes_in, bytes_out;

/* encoders */
struct encoder {
    char port;
    int pin_a, pin_b;
    int mirrored;
    int64_t pos;    /* quarter steps emitted */
    int64_t target; /* quarter steps the world's angle asks for */
    uint64_t edge_cycles;
    avr_irq_t *irq_a, *irq_b;
};
static struct encoder enc[2] = {
    {'D', 2, 4, 0, 0, 0, 0, NULL, NULL},
    {'D', 3, 5, 1, 0, 0, 0, NULL, NULL},
};

/* profile: passes through the main loop, seen as executed WDR instructions */
static uint64_t wdr_last, wdr_count, wdr_min = UINT64_MAX, wdr_max;
static double wdr_sum, wdr_sum2;

/* lag */
static int64_t lag_ns, max_lag_ns;
static uint64_t next_state_cycle;
static float last_duty[2] = {2.0f, 2.0f};

static uint64_t mono_ns(void)
{
    struct timespec ts;
    clock_gettime(CLOCK_MONOTONIC, &ts);
    return (uint64_t)ts.tv_sec * 1000000000ull + (uint64_t)ts.tv_nsec;
}

static uint64_t cycles_to_ns(uint64_t c) { return (uint64_t)((double)c * 1e9 / freq); }
static uint64_t us_to_cycles(uint64_t us) { return us * (freq / 1000000u); }

static void die(const char *what)
{
    fprintf(stderr, "board_bridge: %s\n", what);
    exit(2);
}

/* Output to the world never blocks the AVR: messages queue here and go out as the socket
 * takes them. If the world stops reading (a starved process), state reports are skipped
 * (a newer one follows) and, once the queue is full, anything else is dropped and counted:
 * a UART's bytes are lost when nobody reads them, and the AVR's clock keeps running. */
#define OUT_QUEUE (256u * 1024u)
static uint8_t out_q[OUT_QUEUE];
static size_t out_head, out_len;
static uint32_t out_dropped;

static void flush_out(void)
{
    while (out_len) {
        size_t chunk = out_len < OUT_QUEUE - out_head ? out_len : OUT_QUEUE - out_head;
        ssize_t w = send(sock, out_q + out_head, chunk, MSG_DONTWAIT | MSG_NOSIGNAL);
        if (w < 0) {
            if (errno == EINTR) continue;
            if (errno == EAGAIN || errno == EWOULDBLOCK) return;
            exit(0); /* the world went away */
        }
        out_head = (out_head + (size_t)w) % OUT_QUEUE;
        out_len -= (size_t)w;
    }
    out_head = 0;
}

static void queue_bytes(const uint8_t *p, size_t n)
{
    for (size_t i = 0; i < n; i++) out_q[(out_head + out_len + i) % OUT_QUEUE] = p[i];
    out_len += n;
}

static void send_msg(uint8_t type, const void *payload, size_t len)
{
    flush_out();
    if (type == M_STATE && out_len) return; /* the world is behind: it gets the next one */
    if (out_len + 3 + len > OUT_QUEUE) {
        out_dropped++;
        return;
    }
    uint8_t head[3] = {type, (uint8_t)len, (uint8_t)(len >> 8)};
    queue_bytes(head, 3);
    queue_bytes(payload, len);
    flush_out();
}

static void put_u64(uint8_t *p, uint64_t v) { memcpy(p, &v, 8); }
static void put_u32(uint8_t *p, uint32_t v) { memcpy(p, &v, 4); }

/* -- the board's TCP port: the robot's host connects here as to /dev/ttyACM0 ------------- */

static int listen_fd = -1, client_fd = -1;
static uint32_t connections, dtr_boot_ms = 300;
#define CLIENT_OUT (64u * 1024u)
static uint8_t client_out[CLIENT_OUT];
static size_t client_out_len;

static void send_client_state(void)
{
    uint8_t p[5];
    put_u32(p, connections);
    p[4] = client_fd >= 0;
    send_msg(M_CLIENT, p, sizeof p);
}

static void close_client(void)
{
    if (client_fd >= 0) {
        close(client_fd);
        client_fd = -1;
        client_out_len = 0;
        send_client_state();
    }
}

static void flush_client(void)
{
    while (client_fd >= 0 && client_out_len) {
        ssize_t w = send(client_fd, client_out, client_out_len, MSG_DONTWAIT | MSG_NOSIGNAL);
        if (w < 0) {
            if (errno == EINTR) continue;
            if (errno != EAGAIN && errno != EWOULDBLOCK) close_client();
            return;
        }
        memmove(client_out, client_out + w, client_out_len - (size_t)w);
        client_out_len -= (size_t)w;
    }
}

static void to_client(uint8_t byte)
{
    /* A UART never waits for its reader: bytes beyond the buffer are lost. */
    if (client_fd >= 0 && client_out_len < CLIENT_OUT) client_out[client_out_len++] = byte;
}

static int start_listening(const char *host, uint16_t port)
{
    int fd = socket(AF_INET, SOCK_STREAM | SOCK_NONBLOCK | SOCK_CLOEXEC, 0);
    if (fd < 0) return -errno;
    int one = 1;
    setsockopt(fd, SOL_SOCKET, SO_REUSEADDR, &one, sizeof one);
    struct sockaddr_in addr;
    memset(&addr, 0, sizeof addr);
    addr.sin_family = AF_INET;
    addr.sin_port = htons(port);
    if (inet_pton(AF_INET, host, &addr.sin_addr) != 1) {
        close(fd);
        return -EINVAL;
    }
    if (bind(fd, (struct sockaddr *)&addr, sizeof addr) < 0 || listen(fd, 2) < 0) {
        int err = errno;
        close(fd);
        return -err;
    }
    socklen_t len = sizeof addr;
    getsockname(fd, (struct sockaddr *)&addr, &len);
    listen_fd = fd;
    return ntohs(addr.sin_port);
}

/* -- motors ------------------------------------------------------------------------------ */

static int pin_out(uint8_t ddr_reg, uint8_t port_reg, int bit)
{
    return (avr->data[ddr_reg] >> bit) & (avr->data[port_reg] >> bit) & 1;
}

static float duty_of(uint8_t ocr_reg, int com_bit, uint8_t pwm_bit, int in1, int in2)
{
    if (!powered || total_cycles < held_until) return 0.0f;
    uint16_t top = (uint16_t)(avr->data[R_ICR1L] | (avr->data[R_ICR1L + 1] << 8));
    uint16_t ocr = (uint16_t)(avr->data[ocr_reg] | (avr->data[ocr_reg + 1] << 8));
    int connected = ((avr->data[R_TCCR1A] >> com_bit) & 1) && ((avr->data[R_DDRB] >> pwm_bit) & 1);
    if (!connected || top == 0 || ocr == 0) return 0.0f;
    float duty = ocr >= top ? 1.0f : (float)ocr / (float)top;
    if (in1 && !in2) return duty;
    if (in2 && !in1) return -duty;
    return 0.0f; /* both low: coast; both high: brake */
}

static void motor_duties(float out[2])
{
    out[0] = duty_of(R_OCR1AL, COM1A1, 1, pin_out(R_DDRD, R_PORTD, 7), pin_out(R_DDRB, R_PORTB, 0));
    out[1] = duty_of(R_OCR1BL, COM1B1, 2, pin_out(R_DDRB, R_PORTB, 3), pin_out(R_DDRB, R_PORTB, 4));
}

static void send_state(void)
{
    float duty[2];
    motor_duties(duty);
    uint8_t p[8 + 8 + 8 + 4 + 4 + 4 + 4 + 1 + 8 + 8];
    put_u64(p, total_cycles);
    memcpy(p + 8, &lag_ns, 8);
    memcpy(p + 16, &max_lag_ns, 8);
    memcpy(p + 24, &duty[0], 4);
    memcpy(p + 28, &duty[1], 4);
    put_u32(p + 32, boots);
    put_u32(p + 36, watchdog_resets);
    p[40] = (uint8_t)((powered ? 1 : 0) | (total_cycles < held_until ? 2 : 0));
    put_u64(p + 41, bytes_in);
    put_u64(p + 49, bytes_out);
    send_msg(M_STATE, p, sizeof p);
    last_duty[0] = duty[0];
    last_duty[1] = duty[1];
}

static void send_profile(void)
{
    uint8_t p[8 * 6];
    double mean = wdr_count > 1 ? wdr_sum / (double)(wdr_count - 1) : 0.0;
    double var = wdr_count > 2 ? wdr_sum2 / (double)(wdr_count - 1) - mean * mean : 0.0;
    double sd = var > 0 ? sqrt(var) : 0.0;
    put_u64(p, wdr_count);
    put_u64(p + 8, wdr_min == UINT64_MAX ? 0 : wdr_min);
    put_u64(p + 16, wdr_max);
    memcpy(p + 24, &mean, 8);
    memcpy(p + 32, &sd, 8);
    put_u64(p + 40, total_cycles);
    send_msg(M_PROFILED, p, sizeof p);
}

/* -- UART ---------------------------------------------------------------------------------- */

static void flush_tx(void)
{
    if (!tx_len) return;
    uint8_t p[8 + MAX_MSG];
    put_u64(p, tx_first_cycle);
    memcpy(p + 8, tx_buf, tx_len);
    send_msg(M_UART_OUT, p, 8 + tx_len);
    tx_len = 0;
}

static void uart_out_hook(struct avr_irq_t *irq, uint32_t value, void *param)
{
    (void)irq;
    (void)param;
    if (tx_len == 0) tx_first_cycle = total_cycles;
    tx_buf[tx_len++] = (uint8_t)value;
    to_client((uint8_t)value);
    bytes_out++;
    if (tx_len == MAX_MSG) flush_tx();
}

static void uart_xon_hook(struct avr_irq_t *irq, uint32_t value, void *param)
{
    (void)irq;
    (void)param;
    if (value) uart_xoff = 0;
}

static void uart_xoff_hook(struct avr_irq_t *irq, uint32_t value, void *param)
{
    (void)irq;
    (void)param;
    if (value) uart_xoff = 1;
}

static avr_cycle_count_t uart_timer(struct avr_t *a, avr_cycle_count_t when, void *param)
{
    (void)param;
    if (!rx_len) return 0;
    if (uart_xoff) return when + rx_byte_cycles / 4; /* the receiver's fifo is full: retry */
    avr_raise_irq(avr_io_getirq(a, AVR_IOCTL_UART_GETIRQ('0'), UART_IRQ_INPUT), rx_queue[rx_head]);
    rx_head = (rx_head + 1) % sizeof rx_queue;
    rx_len--;
    bytes_in++;
    return rx_len ? when + rx_byte_cycles : 0;
}

static void uart_start(void)
{
    if (rx_len && avr_cycle_timer_status(avr, uart_timer, NULL) == 0)
        avr_cycle_timer_register(avr, rx_byte_cycles, uart_timer, NULL);
}

/* -- encoders ------------------------------------------------------------------------------- */

static uint8_t port_d_driven; /* the encoders' outputs on PD2..PD5 */

static void encoder_pins(struct encoder *e)
{
    /* Quadrature states, forward: (A,B) = 00, 10, 11, 01. */
    static const uint8_t a_of[4] = {0, 1, 1, 0};
    static const uint8_t b_of[4] = {0, 0, 1, 1};
    int64_t phase = e->mirrored ? -e->pos : e->pos;
    int s = (int)(((phase % 4) + 4) % 4);
    uint8_t mask = (uint8_t)((1u << e->pin_a) | (1u << e->pin_b));
    port_d_driven = (uint8_t)((port_d_driven & ~mask) | (a_of[s] << e->pin_a) | (b_of[s] << e->pin_b));
    /* The encoders drive D2..D5 push-pull: simavr must take their level, not the
     * firmware's pull-ups, whenever it re-evaluates the port (on every write to PORTD,
     * i.e. every motor update, it would otherwise pull a low encoder output high). */
    avr_ioport_t *port_d = (avr_ioport_t *)avr->io[AVR_DATA_TO_IO(R_PORTD)].w.param;
    port_d->external.pull_mask = 0x3C;
    port_d->external.pull_value = port_d_driven;
    avr_raise_irq(e->irq_b, b_of[s]);
    avr_raise_irq(e->irq_a, a_of[s]);
}

static avr_cycle_count_t encoder_timer(struct avr_t *a, avr_cycle_count_t when, void *param)
{
    (void)a;
    struct encoder *e = param;
    if (e->pos == e->target) return 0;
    e->pos += e->target > e->pos ? 1 : -1;
    encoder_pins(e);
    return e->pos == e->target ? 0 : when + e->edge_cycles;
}

static void encoder_target(struct encoder *e, double angle_rad, double span_s)
{
    double quarters = angle_rad / (2.0 * M_PI) * (double)ticks_per_rev * 2.0;
    e->target = (int64_t)floor(quarters);
    int64_t todo = e->target - e->pos;
    avr_cycle_timer_cancel(avr, encoder_timer, e);
    if (todo == 0) return;
    if (!powered) {
        e->pos = e->target; /* an unpowered board sees no edges; it starts where the wheel is */
        return;
    }
    uint64_t span = (uint64_t)(span_s * freq);
    uint64_t n = (uint64_t)(todo < 0 ? -todo : todo);
    e->edge_cycles = span / n;
    if (e->edge_cycles < 40) e->edge_cycles = 40; /* an ISR takes ~40 cycles: no faster */
    avr_cycle_timer_register(avr, e->edge_cycles / 2 + 1, encoder_timer, e);
}

/* simavr's own sleep callback sleeps on the wall clock; the bridge paces time itself. */
static void sleep_none(avr_t *a, avr_cycle_count_t how_long)
{
    (void)a;
    (void)how_long;
}

static void restart_timers(void)
{
    /* simavr re-polls a low INT0/INT1 pin every cycle in the level-triggered mode it starts
     * in after a reset, and keeps polling once the firmware has chosen edges; the firmware
     * only uses edges, so turn the polling off (after every reset: simavr turns it on). */
    avr_extint_set_strict_lvl_trig(avr, 0, 0);
    avr_extint_set_strict_lvl_trig(avr, 1, 0);
    /* avr_reset() drops every cycle timer: re-arm the pending edges and bytes. */
    for (int i = 0; i < 2; i++) {
        encoder_pins(&enc[i]);
        if (enc[i].pos != enc[i].target)
            avr_cycle_timer_register(avr, enc[i].edge_cycles ? enc[i].edge_cycles : 40,
                                     encoder_timer, &enc[i]);
    }
    uart_start();
}

/* -- reset ---------------------------------------------------------------------------------- */

static void mcu_reset(uint8_t mcusr, uint32_t boot_ms)
{
    avr_reset(avr);
    powered = 1;
    pending_mcusr = mcusr;
    held_until = total_cycles + us_to_cycles((uint64_t)boot_ms * 1000u);
    rx_len = 0; /* bytes in flight are lost in the reset */
    tx_len = 0;
    uart_xoff = 0;
}

static void firmware_start(void)
{
    /* The bootloader's wait is over: the firmware starts from its reset vector with the
     * reset cause in MCUSR (the bootloader itself is not simulated). */
    avr->data[R_MCUSR] = pending_mcusr;
    wdrf_seen = pending_mcusr & 0x08u; /* an ordered reset, not the hardware watchdog */
    avr->cycle = 0;
    restart_timers();
    boots++;
    uint8_t p[9];
    put_u64(p, total_cycles);
    p[8] = pending_mcusr;
    send_msg(M_BOOT, p, sizeof p);
}

/* -- messages from the world ------------------------------------------------------------------ */

static uint8_t in_buf[MAX_MSG * 4];
static size_t in_len;

static void handle(uint8_t type, const uint8_t *p, size_t len)
{
    switch (type) {
    case M_UART_IN:
        if (!powered || total_cycles < held_until) break; /* nobody listens */
        for (size_t i = 0; i < len && rx_len < sizeof rx_queue; i++) {
            rx_queue[(rx_head + rx_len) % sizeof rx_queue] = p[i];
            rx_len++;
        }
        uart_start();
        break;
    case M_ENCODER: {
        if (len < 20) die("short encoder message");
        double left, right;
        float span;
        memcpy(&left, p, 8);
        memcpy(&right, p + 8, 8);
        memcpy(&span, p + 16, 4);
        encoder_target(&enc[0], left, span);
        encoder_target(&enc[1], right, span);
        break;
    }
    case M_RESET: {
        if (len < 5) die("short reset message");
        uint32_t boot_ms;
        memcpy(&boot_ms, p + 1, 4);
        mcu_reset(p[0], boot_ms);
        break;
    }
    case M_POWER_OFF:
        avr_reset(avr);
        powered = 0;
        rx_len = 0;
        tx_len = 0;
        break;
    case M_PEEK: {
        if (len < 3) die("short peek message");
        uint16_t addr = (uint16_t)(p[0] | (p[1] << 8));
        uint8_t n = p[2];
        uint8_t out[2 + 255];
        out[0] = p[0];
        out[1] = p[1];
        for (unsigned i = 0; i < n; i++)
            out[2 + i] = (uint32_t)addr + i <= avr->ramend ? avr->data[addr + i] : 0;
        send_msg(M_PEEKED, out, 2u + n);
        break;
    }
    case M_PROFILE:
        send_profile();
        break;
    case M_LISTEN: {
        if (len < 7 || len > 6 + 63) die("bad listen message");
        char host[64];
        uint16_t port = (uint16_t)(p[0] | (p[1] << 8));
        memcpy(&dtr_boot_ms, p + 2, 4);
        memcpy(host, p + 6, len - 6);
        host[len - 6] = 0;
        int32_t bound = listen_fd >= 0 ? -EISCONN : start_listening(host, port);
        send_msg(M_LISTENING, &bound, 4);
        break;
    }
    case M_UNLISTEN:
        close_client();
        if (listen_fd >= 0) close(listen_fd);
        listen_fd = -1;
        send_msg(M_UNLISTENED, NULL, 0);
        break;
    case M_DROP: {
        uint8_t had = client_fd >= 0;
        close_client();
        send_msg(M_DROPPED, &had, 1);
        break;
    }
    case M_QUIT:
        stopping = 1;
        break;
    default:
        die("unknown message type");
    }
}

static void read_socket(int timeout_ms)
{
    struct pollfd pfd = {sock, POLLIN, 0};
    if (poll(&pfd, 1, timeout_ms) <= 0) return;
    ssize_t got = read(sock, in_buf + in_len, sizeof in_buf - in_len);
    if (got == 0) exit(0); /* the world closed its end */
    if (got < 0) {
        if (errno == EINTR || errno == EAGAIN) return;
        exit(0);
    }
    in_len += (size_t)got;
    size_t at = 0;
    while (in_len - at >= 3) {
        size_t len = (size_t)(in_buf[at + 1] | (in_buf[at + 2] << 8));
        if (in_len - at < 3 + len) break;
        handle(in_buf[at], in_buf + at + 3, len);
        at += 3 + len;
    }
    memmove(in_buf, in_buf + at, in_len - at);
    in_len -= at;
}

static void service_network(void)
{
    if (listen_fd >= 0) {
        int fd = accept4(listen_fd, NULL, NULL, SOCK_NONBLOCK | SOCK_CLOEXEC);
        if (fd >= 0) {
            /* A new connection replaces the old one and resets the MCU, as the DTR line of
             * an Uno's USB serial port does when the port is opened. */
            close_client();
            int one = 1;
            setsockopt(fd, IPPROTO_TCP, TCP_NODELAY, &one, sizeof one);
            client_fd = fd;
            connections++;
            mcu_reset(0x02, dtr_boot_ms);
            send_client_state();
        }
    }
    if (client_fd >= 0) {
        uint8_t buf[4096];
        ssize_t got = recv(client_fd, buf, sizeof buf, MSG_DONTWAIT);
        if (got == 0) {
            close_client();
        } else if (got > 0) {
            handle(M_UART_IN, buf, (size_t)got);
        } else if (errno != EAGAIN && errno != EWOULDBLOCK && errno != EINTR) {
            close_client();
        }
    }
    flush_client();
}

/* -- running ---------------------------------------------------------------------------------- */

static void run_until(uint64_t end)
{
    while (total_cycles < end && !stopping) {
        if (!powered || total_cycles < held_until) {
            uint64_t to = powered && held_until < end ? held_until : end;
            total_cycles = to;
            if (powered && total_cycles >= held_until && held_until) {
                held_until = 0;
                firmware_start();
            }
            continue;
        }
        if (profile && avr->flash[avr->pc] == 0xA8 && avr->flash[avr->pc + 1] == 0x95) {
            /* WDR: the main loop feeds the watchdog once per pass */
            if (wdr_count) {
                uint64_t d = total_cycles - wdr_last;
                if (d < wdr_min) wdr_min = d;
                if (d > wdr_max) wdr_max = d;
                wdr_sum += (double)d;
                wdr_sum2 += (double)d * (double)d;
            }
            wdr_count++;
            wdr_last = total_cycles;
        }
        avr_cycle_count_t before = avr->cycle;
        int state = avr_run(avr);
        /* simavr's watchdog reset may restart avr->cycle at 0 */
        total_cycles += avr->cycle >= before ? avr->cycle - before : avr->cycle;
        /* The hardware watchdog fired: simavr reset the core and set WDRF in MCUSR, which the
         * firmware's early_init clears a few instructions later. */
        uint8_t wdrf = avr->data[R_MCUSR] & 0x08u;
        if (wdrf && !wdrf_seen) {
            watchdog_resets++;
            boots++;
            wdr_count = 0;
            restart_timers();
            uint8_t p[9];
            put_u64(p, total_cycles);
            p[8] = avr->data[R_MCUSR];
            send_msg(M_BOOT, p, sizeof p);
        }
        wdrf_seen = wdrf;
        if (state == cpu_Done || state == cpu_Crashed) {
            fprintf(stderr, "board_bridge: the AVR stopped (state %d) at pc 0x%04x\n", state,
                    (unsigned)avr->pc);
            exit(3);
        }
    }
}

static void on_signal(int sig)
{
    (void)sig;
    stopping = 1;
}

int main(int argc, char **argv)
{
    const char *elf = NULL;
    for (int i = 1; i < argc; i++) {
        if (!strcmp(argv[i], "--elf") && i + 1 < argc) elf = argv[++i];
        else if (!strcmp(argv[i], "--fd") && i + 1 < argc) sock = atoi(argv[++i]);
        else if (!strcmp(argv[i], "--ticks-per-rev") && i + 1 < argc)
            ticks_per_rev = (uint32_t)strtoul(argv[++i], NULL, 10);
        else if (!strcmp(argv[i], "--baud") && i + 1 < argc) baud = atof(argv[++i]);
        else if (!strcmp(argv[i], "--freq") && i + 1 < argc)
            freq = (uint32_t)strtoul(argv[++i], NULL, 10);
        else if (!strcmp(argv[i], "--profile")) profile = 1;
        else {
            fprintf(stderr,
                    "usage: board_bridge --elf FIRMWARE.elf --fd N [--ticks-per-rev 1440] "
                    "[--baud 115200] [--freq 16000000] [--profile]\n");
            return 2;
        }
    }
    if (!elf || sock < 0 || ticks_per_rev == 0 || baud <= 0 || freq < 1000000u)
        die("--elf and --fd are required (see --help)");
    signal(SIGTERM, on_signal);
    signal(SIGINT, on_signal);
    signal(SIGPIPE, SIG_IGN);

    elf_firmware_t fw;
    memset(&fw, 0, sizeof fw);
    if (elf_read_firmware(elf, &fw) != 0) die("cannot read the ELF file");
    avr = avr_make_mcu_by_name("atmega328p");
    if (!avr) die("simavr has no atmega328p");
    avr_init(avr);
    fw.frequency = freq;
    strcpy(fw.mmcu, "atmega328p");
    avr_load_firmware(avr, &fw);
    avr->frequency = freq;
    avr->log = LOG_NONE;
    avr->sleep = sleep_none;

    uint32_t flags = 0;
    avr_ioctl(avr, AVR_IOCTL_UART_GET_FLAGS('0'), &flags);
    flags &= ~(uint32_t)(AVR_UART_FLAG_STDIO | AVR_UART_FLAG_POLL_SLEEP);
    avr_ioctl(avr, AVR_IOCTL_UART_SET_FLAGS('0'), &flags);
    avr_irq_register_notify(avr_io_getirq(avr, AVR_IOCTL_UART_GETIRQ('0'), UART_IRQ_OUTPUT),
                            uart_out_hook, NULL);
    avr_irq_register_notify(avr_io_getirq(avr, AVR_IOCTL_UART_GETIRQ('0'), UART_IRQ_OUT_XON),
                            uart_xon_hook, NULL);
    avr_irq_register_notify(avr_io_getirq(avr, AVR_IOCTL_UART_GETIRQ('0'), UART_IRQ_OUT_XOFF),
                            uart_xoff_hook, NULL);
    /* 8N1: start, 8 data, stop = 10 bit times per byte */
    rx_byte_cycles = (uint64_t)(10.0 * freq / baud + 0.5);
    for (int i = 0; i < 2; i++) {
        enc[i].irq_a = avr_io_getirq(avr, AVR_IOCTL_IOPORT_GETIRQ(enc[i].port), enc[i].pin_a);
        enc[i].irq_b = avr_io_getirq(avr, AVR_IOCTL_IOPORT_GETIRQ(enc[i].port), enc[i].pin_b);
    }
    /* Power-on: the firmware starts at once (no bootloader wait on the first power-up). */
    pending_mcusr = 0x01;
    firmware_start();

    uint8_t ready[4];
    put_u32(ready, freq);
    send_msg(M_READY, ready, 4);

    wall_origin_ns = mono_ns();
    const uint64_t slice = us_to_cycles(SLICE_US);
    next_state_cycle = 0;
    while (!stopping) {
        run_until(total_cycles + slice);
        flush_tx();
        float duty[2];
        motor_duties(duty);
        if (total_cycles >= next_state_cycle || duty[0] != last_duty[0] || duty[1] != last_duty[1]) {
            send_state();
            next_state_cycle = total_cycles + us_to_cycles(STATE_PERIOD_US);
        }
        int64_t ahead_ns = (int64_t)cycles_to_ns(total_cycles) - (int64_t)(mono_ns() - wall_origin_ns);
        lag_ns = ahead_ns < 0 ? -ahead_ns : 0;
        if (lag_ns > max_lag_ns) max_lag_ns = lag_ns;
        if (ahead_ns > 0) {
            /* Ahead of the wall clock: wait, but take the world's messages meanwhile. */
            uint64_t deadline = wall_origin_ns + cycles_to_ns(total_cycles);
            for (;;) {
                uint64_t now = mono_ns();
                if (now >= deadline || stopping) break;
                uint64_t wait = deadline - now;
                struct timespec ts = {(time_t)(wait / 1000000000u), (long)(wait % 1000000000u)};
                struct pollfd pfd[3] = {{sock, POLLIN, 0}, {listen_fd, POLLIN, 0},
                                        {client_fd, POLLIN, 0}};
                if (ppoll(pfd, 3, &ts, NULL) > 0) {
                    if (pfd[0].revents) read_socket(0);
                    if (pfd[1].revents || pfd[2].revents) service_network();
                }
            }
        }
        read_socket(0);
        service_network();
        flush_out();
    }
    flush_tx();
    avr_terminate(avr);
    return 0;
}
