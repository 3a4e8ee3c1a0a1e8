/* Host board: the MCU's CAN side as a Lawicel/slcan adapter on a pty, so python-can's stock `slcan`
 * backend talks to the host build as to a USB adapter (docs/protocol.md, "Host board: slcan
 * adapter on a pty"). The emulated bus has two nodes, the adapter and the MCU: while the adapter's
 * channel is closed, or its bit rate is not the MCU's, nothing passes either way. */
#ifndef _GNU_SOURCE
#define _GNU_SOURCE
#endif
#include "host_slcan.h"

#include <errno.h>
#include <fcntl.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <termios.h>
#include <unistd.h>

#include "../can_map.h"
#include "../hal.h"

#define LINE_MAX_LEN 40u         /* longest command: T + 8 id + 1 dlc + 16 data = 26 */
#define OUT_CAP      65536u
#define RXQ_SIZE     256u        /* frames from the computer waiting for the MCU core */
#define MCU_BITRATE_CODE 6       /* S6 = 500 kbit/s */

static const char HEX[] = "0123456789ABCDEF";

static struct {
    int fd;                      /* pty master */
    int slave_fd;                /* our own handle on the slave: keeps the pty alive between opens */
    uint64_t rx_total;
    char line[LINE_MAX_LEN];
    size_t line_len;
    bool line_overflow;
    bool open;
    bool listen_only;
    int bitrate_code;            /* -1 until S<n> */
    char out[OUT_CAP];
    size_t out_len;
    struct { uint32_t id; uint8_t len; uint8_t data[8]; } rxq[RXQ_SIZE];
    uint32_t rxq_head;
    uint32_t rxq_tail;
    bool overrun;
    bool bus_off;
    uint32_t bus_off_until;
    uint16_t bus_offs;
    uint8_t tec;
} s = {.fd = -1, .slave_fd = -1, .bitrate_code = -1};

static void fail(const char *what)
{
    fprintf(stderr, "motor_ctrl: can-slcan: %s: %s\n", what, strerror(errno));
    exit(2);
}

void slcan_open_pty(const char *link)
{
    int m = posix_openpt(O_RDWR | O_NOCTTY);
    if (m < 0 || grantpt(m) < 0 || unlockpt(m) < 0) {
        fail("posix_openpt");
    }
    const char *slave = ptsname(m);
    if (slave == NULL) {
        fail("ptsname");
    }
    int sl = open(slave, O_RDWR | O_NOCTTY);
    if (sl < 0) {
        fail("open pty slave");
    }
    struct termios tio;
    if (tcgetattr(sl, &tio) < 0) {
        fail("tcgetattr");
    }
    cfmakeraw(&tio);
    cfsetispeed(&tio, B115200);
    cfsetospeed(&tio, B115200);
    if (tcsetattr(sl, TCSANOW, &tio) < 0) {
        fail("tcsetattr");
    }
    (void)unlink(link);
    if (symlink(slave, link) < 0) {
        fail("symlink");
    }
    int fl = fcntl(m, F_GETFL);
    if (fl < 0 || fcntl(m, F_SETFL, fl | O_NONBLOCK) < 0) {
        fail("fcntl");
    }
    s.fd = m;
    s.slave_fd = sl;
    printf("can %s\n", slave);
}

int slcan_fd(void) { return s.fd; }
bool slcan_tx_pending(void) { return s.out_len > 0u; }
uint64_t slcan_rx_total(void) { return s.rx_total; }

void slcan_flush(void)
{
    while (s.fd >= 0 && s.out_len > 0u) {
        ssize_t w = write(s.fd, s.out, s.out_len);
        if (w <= 0) {
            return; /* EAGAIN: the computer reads slowly; whole records stay queued */
        }
        memmove(s.out, s.out + w, s.out_len - (size_t)w);
        s.out_len -= (size_t)w;
    }
}

static bool out_put(const char *text, size_t n)
{
    if (n > OUT_CAP - s.out_len) {
        slcan_flush();
        if (n > OUT_CAP - s.out_len) {
            return false;
        }
    }
    memcpy(s.out + s.out_len, text, n);
    s.out_len += n;
    return true;
}

static void reply(const char *text) { (void)out_put(text, strlen(text)); }
static void ok(void) { reply("\r"); }
static void err(void) { reply("\a"); }

/* Frames pass between the adapter and the MCU only on a working, common bus. */
static bool bus_up(void)
{
    return s.open && s.bitrate_code == MCU_BITRATE_CODE && !s.bus_off;
}

static int hexval(char c)
{
    if (c >= '0' && c <= '9') {
        return c - '0';
    }
    if (c >= 'A' && c <= 'F') {
        return c - 'A' + 10;
    }
    if (c >= 'a' && c <= 'f') {
        return c - 'a' + 10;
    }
    return -1;
}

static bool parse_hex(const char *p, size_t n, uint32_t *v)
{
    uint32_t x = 0;
    for (size_t i = 0; i < n; i++) {
        int d = hexval(p[i]);
        if (d < 0) {
            return false;
        }
        x = (x << 4) | (uint32_t)d;
    }
    *v = x;
    return true;
}

/* t/T/r/R: a frame for the bus. Returns false when malformed. */
static bool frame_cmd(const char *l, size_t n)
{
    bool ext = l[0] == 'T' || l[0] == 'R';
    bool rtr = l[0] == 'r' || l[0] == 'R';
    size_t idn = ext ? 8u : 3u;
    uint32_t id;
    uint32_t dlc;
    if (n < 1u + idn + 1u || !parse_hex(l + 1, idn, &id) || !parse_hex(l + 1 + idn, 1, &dlc) ||
        dlc > 8u || id > (ext ? 0x1FFFFFFFu : 0x7FFu)) {
        return false;
    }
    size_t want = 1u + idn + 1u + (rtr ? 0u : 2u * dlc);
    if (n != want) {
        return false;
    }
    uint8_t data[8];
    for (uint32_t i = 0; !rtr && i < dlc; i++) {
        uint32_t b;
        if (!parse_hex(l + 2 + idn + 2u * i, 2, &b)) {
            return false;
        }
        data[i] = (uint8_t)b;
    }
    if (!s.open || s.listen_only) {
        return false;
    }
    if (!bus_up()) {
        return true; /* sent into a bus nobody hears (bit-rate mismatch, bus-off): lost */
    }
    if (s.rxq_head - s.rxq_tail >= RXQ_SIZE) {
        s.overrun = true;
        return true;
    }
    uint32_t k = s.rxq_head % RXQ_SIZE;
    s.rxq[k].id = id | (ext ? CAN_ID_EXT_FLAG : 0u) | (rtr ? CAN_ID_RTR_FLAG : 0u);
    s.rxq[k].len = (uint8_t)dlc;
    memcpy(s.rxq[k].data, data, rtr ? 0u : dlc);
    s.rxq_head++;
    return true;
}

static void command(const char *l, size_t n)
{
    if (n == 0u) {
        ok();
        return;
    }
    switch (l[0]) {
    case 'S':
        if (n == 2u && l[1] >= '0' && l[1] <= '8' && !s.open) {
            s.bitrate_code = l[1] - '0';
            ok();
        } else {
            err();
        }
        break;
    case 'O':
    case 'L':
        if (n == 1u && !s.open && s.bitrate_code >= 0) {
            s.open = true;
            s.listen_only = l[0] == 'L';
            ok();
        } else {
            err();
        }
        break;
    case 'C':
        if (n == 1u && s.open) {
            s.open = false;
            s.listen_only = false;
            s.overrun = false;
            /* a closed adapter hears nothing: drop the MCU's frames still queued here, but
             * finish the record the pty already has the start of (never cut a line) */
            char *end = memchr(s.out, '\r', s.out_len);
            s.out_len = end != NULL ? (size_t)(end - s.out) + 1u : 0u;
            ok();
        } else {
            err();
        }
        break;
    case 't':
    case 'T':
    case 'r':
    case 'R':
        if (frame_cmd(l, n)) {
            reply(l[0] == 'T' ? "Z\r" : "z\r");
        } else {
            err();
        }
        break;
    case 'V':
        reply("V1013\r");
        break;
    case 'N':
        reply("NAINS\r");
        break;
    case 'F':
        if (s.open) {
            char f[5];
            unsigned v = (s.overrun ? 0x08u : 0u) | (s.tec >= 96u ? 0x04u : 0u) |
                         (s.tec >= 128u ? 0x20u : 0u) | (s.bus_off ? 0x80u : 0u);
            f[0] = 'F';
            f[1] = HEX[(v >> 4) & 0xFu];
            f[2] = HEX[v & 0xFu];
            f[3] = '\r';
            f[4] = '\0';
            s.overrun = false;
            reply(f);
        } else {
            err();
        }
        break;
    case 'M':
    case 'm':
        ok(); /* acceptance code/mask: accepted, not applied */
        break;
    case 'Z':
        if (n == 2u && l[1] == '0') {
            ok();
        } else {
            err();
        }
        break;
    default:
        err();
        break;
    }
}

void slcan_pump(void)
{
    if (s.fd < 0) {
        return;
    }
    char buf[4096];
    for (;;) {
        ssize_t r = read(s.fd, buf, sizeof buf);
        if (r <= 0) {
            return; /* EAGAIN, or EIO while nobody has the slave open */
        }
        s.rx_total += (uint64_t)r;
        for (ssize_t i = 0; i < r; i++) {
            char c = buf[i];
            if (c == '\r') {
                if (s.line_overflow) {
                    err();
                } else {
                    command(s.line, s.line_len);
                }
                s.line_len = 0;
                s.line_overflow = false;
            } else if (c == '\n') {
                continue; /* some tools end lines with \r\n */
            } else if (s.line_len < LINE_MAX_LEN) {
                s.line[s.line_len++] = c;
            } else {
                s.line_overflow = true;
            }
        }
        slcan_flush();
    }
}

void slcan_bus_off(uint32_t now_ms, uint32_t for_ms)
{
    if (!s.bus_off) {
        s.bus_offs++;
    }
    s.bus_off = true;
    s.tec = 255;
    s.bus_off_until = now_ms + for_ms;
}

void slcan_service(uint32_t now_ms)
{
    if (s.bus_off && (int32_t)(now_ms - s.bus_off_until) >= 0) {
        s.bus_off = false; /* automatic recovery (128 x 11 recessive bits seen) */
        s.tec = 0;
    }
}

/* ---- HAL (CAN) ---------------------------------------------------------------------------- */

bool hal_can_send(uint32_t id, const uint8_t *data, uint8_t len)
{
    if (s.fd < 0 || !bus_up() || len > 8u || id > 0x7FFu) {
        return false; /* no adapter on the bus: not acknowledged, dropped */
    }
    char rec[6 + 16];
    size_t n = 0;
    rec[n++] = 't';
    rec[n++] = HEX[(id >> 8) & 0xFu];
    rec[n++] = HEX[(id >> 4) & 0xFu];
    rec[n++] = HEX[id & 0xFu];
    rec[n++] = (char)('0' + len);
    for (uint8_t i = 0; i < len; i++) {
        rec[n++] = HEX[data[i] >> 4];
        rec[n++] = HEX[data[i] & 0xFu];
    }
    rec[n++] = '\r';
    return out_put(rec, n);
}

bool hal_can_recv(uint32_t *id, uint8_t *data, uint8_t *len)
{
    if (s.rxq_tail == s.rxq_head) {
        return false;
    }
    uint32_t k = s.rxq_tail % RXQ_SIZE;
    *id = s.rxq[k].id;
    *len = s.rxq[k].len;
    memcpy(data, s.rxq[k].data, s.rxq[k].len);
    s.rxq_tail++;
    return true;
}

bool hal_can_bus_off(void) { return s.bus_off; }

void hal_can_counters(uint8_t *tec, uint8_t *rec, uint16_t *bus_offs)
{
    *tec = s.tec;
    *rec = 0;
    *bus_offs = s.bus_offs;
}
