/* Host board: the MCU program as a POSIX process for the HIL simulator.
 *
 *   motor_ctrl --uart pty:LINK | tcp:PORT  --plant unix:PATH | tcp:PORT | none
 *              [--clock realtime|lockstep] [--drive differential|ackermann]
 *
 * UART: a pseudo-terminal (raw mode, slave symlinked to LINK) or a TCP listener on 127.0.0.1 (one
 * client at a time, e.g. pyserial's socket://). Plant port: the MCU listens (unix socket at PATH or
 * TCP on 127.0.0.1:PORT) and the simulator connects; records are PLANT_IN/PLANT_OUT from
 * docs/protocol.md. Stdout gets one `uart <path>` line and one `plant <address>` line, then
 * the program blocks until the simulator connects. SIGTERM: outputs to zero, exit 0. Plant port
 * closed: PLANT_LOST, outputs to zero, exit 0. */
#ifndef _GNU_SOURCE
#define _GNU_SOURCE
#endif
#include <errno.h>
#include <fcntl.h>
#include <netinet/in.h>
#include <netinet/tcp.h>
#include <poll.h>
#include <signal.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/socket.h>
#include <sys/un.h>
#include <termios.h>
#include <time.h>
#include <unistd.h>

#include "../hal.h"
#include "../motor_ctrl.h"
#include "../params.h"
#include "../protocol.h"
#include "host_slcan.h"
#include "plant.h"

#define RX_RING  16384u
#define TX_QUEUE 4096u   /* like a UART: what nobody reads is soon lost, not kept for later */
#define LOCKSTEP_RX_WAIT_MS 2000

typedef enum { MODE_REALTIME, MODE_LOCKSTEP } clock_mode_t;

static struct {
    clock_mode_t clock;
    int uart_fd;          /* pty master or connected TCP client; -1 if none */
    int uart_slave_fd;    /* our own handle on the pty slave: keeps the pty alive between opens */
    int uart_listen_fd;   /* TCP UART listener, -1 for pty */
    int plant_fd;         /* connected simulator, -1 for --plant none */
    uint8_t rx[RX_RING];
    size_t rx_head;
    size_t rx_tail;
    uint64_t rx_total;    /* link bytes received since start */
    uint64_t tx_total;    /* link bytes written to the UART since start */
    uint8_t tx[TX_QUEUE];
    size_t tx_len;
    uint64_t t0_ns;
    uint64_t virt_us;     /* lockstep clock */
    int32_t enc_a;
    int32_t enc_b;
    uint16_t battery_mv;
    int16_t out_a;
    int16_t out_b;
    uint64_t out_time_us;
    uint8_t plant_in[PLANT_IN_LEN];
    size_t plant_in_len;
} h;

static volatile sig_atomic_t stop_requested;
static volatile sig_atomic_t bus_off_requested;   /* SIGUSR1: simulate a CAN bus-off */
#define SIM_BUS_OFF_MS 500u   /* longer than the computer's default link_timeout_ms */

static void die(const char *what)
{
    fprintf(stderr, "motor_ctrl: %s: %s\n", what, strerror(errno));
    exit(2);
}

static void usage(void)
{
    fprintf(stderr, "usage: motor_ctrl --uart pty:LINK|tcp:PORT --plant unix:PATH|tcp:PORT|none "
                    "[--clock realtime|lockstep] [--drive differential|ackermann] "
                    "[--can-slcan pty:LINK [--can-node 1..15]]\n");
    exit(2);
}

static uint64_t mono_ns(void)
{
    struct timespec ts;
    clock_gettime(CLOCK_MONOTONIC, &ts);
    return (uint64_t)ts.tv_sec * 1000000000u + (uint64_t)ts.tv_nsec;
}

static void set_nonblock(int fd)
{
    int fl = fcntl(fd, F_GETFL);
    if (fl < 0 || fcntl(fd, F_SETFL, fl | O_NONBLOCK) < 0) {
        die("fcntl");
    }
}

/* ---- HAL ---------------------------------------------------------------------------------- */

void hal_init(void) {}

size_t hal_uart_read(uint8_t *buf, size_t cap)
{
    size_t n = 0;
    while (n < cap && h.rx_tail != h.rx_head) {
        buf[n++] = h.rx[h.rx_tail];
        h.rx_tail = (h.rx_tail + 1u) % RX_RING;
    }
    return n;
}

static void tx_flush(void)
{
    if (h.uart_fd < 0) {
        h.tx_len = 0; /* no TCP client: nobody to hear it */
        return;
    }
    while (h.tx_len > 0u) {
        ssize_t w = write(h.uart_fd, h.tx, h.tx_len);
        if (w <= 0) {
            return; /* EAGAIN: the reader is slow; the queue keeps whole frames */
        }
        memmove(h.tx, h.tx + w, h.tx_len - (size_t)w);
        h.tx_len -= (size_t)w;
        h.tx_total += (uint64_t)w;
    }
}

size_t hal_uart_write(const uint8_t *buf, size_t len)
{
    if (len > TX_QUEUE - h.tx_len) {
        tx_flush();
        if (len > TX_QUEUE - h.tx_len) {
            return 0; /* whole frames only: the core counts the drop */
        }
    }
    memcpy(h.tx + h.tx_len, buf, len);
    h.tx_len += len;
    tx_flush();
    return len;
}

/* hal_can_*: board/host_slcan.c (the slcan adapter on a pty; without --can-slcan nothing passes) */
void hal_outputs_config(uint8_t drive_type) { (void)drive_type; }

void hal_outputs_write(int16_t out_a, int16_t out_b)
{
    h.out_a = out_a;
    h.out_b = out_b;
    h.out_time_us = hal_micros();
}

void hal_encoders_read(int32_t *enc_a, int32_t *enc_b)
{
    *enc_a = h.enc_a;
    *enc_b = h.enc_b;
}

uint16_t hal_battery_mv(void) { return h.battery_mv; }

uint64_t hal_micros(void)
{
    if (h.clock == MODE_LOCKSTEP) {
        return h.virt_us;
    }
    return (mono_ns() - h.t0_ns) / 1000u;
}

uint32_t hal_millis(void) { return (uint32_t)(hal_micros() / 1000u); }
void hal_iwdg_kick(void) {}
bool hal_reset_was_iwdg(void) { return false; }

static void send_plant_out(void);

void hal_enter_bootloader(void)
{
    hal_outputs_write(0, 0);
    send_plant_out();
    tx_flush();
    printf("bootloader\n");
    fflush(stdout);
    exit(0);
}

/* ---- link channel ------------------------------------------------------------------------- */

static void open_pty(const char *link)
{
    int m = posix_openpt(O_RDWR | O_NOCTTY);
    if (m < 0 || grantpt(m) < 0 || unlockpt(m) < 0) {
        die("posix_openpt");
    }
    const char *slave = ptsname(m);
    if (slave == NULL) {
        die("ptsname");
    }
    int s = open(slave, O_RDWR | O_NOCTTY);
    if (s < 0) {
        die("open pty slave");
    }
    struct termios tio;
    if (tcgetattr(s, &tio) < 0) {
        die("tcgetattr");
    }
    cfmakeraw(&tio);
    cfsetispeed(&tio, B115200);
    cfsetospeed(&tio, B115200);
    if (tcsetattr(s, TCSANOW, &tio) < 0) {
        die("tcsetattr");
    }
    (void)unlink(link);
    if (symlink(slave, link) < 0) {
        die("symlink");
    }
    set_nonblock(m);
    h.uart_fd = m;
    h.uart_slave_fd = s;
    printf("uart %s\n", slave);
}

static int listen_tcp(const char *port_s, int *bound_port)
{
    char *end;
    long port = strtol(port_s, &end, 10);
    if (*end != '\0' || port < 0 || port > 65535) {
        usage();
    }
    int fd = socket(AF_INET, SOCK_STREAM, 0);
    if (fd < 0) {
        die("socket");
    }
    int one = 1;
    (void)setsockopt(fd, SOL_SOCKET, SO_REUSEADDR, &one, sizeof one);
    struct sockaddr_in a;
    memset(&a, 0, sizeof a);
    a.sin_family = AF_INET;
    a.sin_addr.s_addr = htonl(INADDR_LOOPBACK);
    a.sin_port = htons((uint16_t)port);
    if (bind(fd, (struct sockaddr *)&a, sizeof a) < 0 || listen(fd, 1) < 0) {
        die("bind/listen tcp");
    }
    socklen_t al = sizeof a;
    if (getsockname(fd, (struct sockaddr *)&a, &al) < 0) {
        die("getsockname");
    }
    *bound_port = ntohs(a.sin_port);
    return fd;
}

static void uart_accept(void)
{
    int c = accept(h.uart_listen_fd, NULL, NULL);
    if (c < 0) {
        return;
    }
    if (h.uart_fd >= 0) {
        close(c); /* one computer at a time */
        return;
    }
    int one = 1;
    (void)setsockopt(c, IPPROTO_TCP, TCP_NODELAY, &one, sizeof one);
    set_nonblock(c);
    h.uart_fd = c;
}

/* Move waiting link bytes into the rx ring; a TCP client that went away is dropped. */
static void uart_pump(void)
{
    if (h.uart_fd < 0) {
        return;
    }
    for (;;) {
        size_t space = (h.rx_tail + RX_RING - h.rx_head - 1u) % RX_RING;
        if (space == 0u) {
            return;
        }
        size_t chunk = RX_RING - h.rx_head;
        if (chunk > space) {
            chunk = space;
        }
        ssize_t r = read(h.uart_fd, h.rx + h.rx_head, chunk);
        if (r > 0) {
            h.rx_head = (h.rx_head + (size_t)r) % RX_RING;
            h.rx_total += (uint64_t)r;
            continue;
        }
        if (r == 0 || (errno != EAGAIN && errno != EINTR)) {
            if (h.uart_listen_fd >= 0) { /* TCP client left: wait for the next one */
                close(h.uart_fd);
                h.uart_fd = -1;
                h.tx_len = 0;
            }
        }
        return;
    }
}

/* ---- plant port --------------------------------------------------------------------------- */

static int listen_unix(const char *path)
{
    int fd = socket(AF_UNIX, SOCK_STREAM, 0);
    if (fd < 0) {
        die("socket");
    }
    struct sockaddr_un a;
    memset(&a, 0, sizeof a);
    a.sun_family = AF_UNIX;
    if (strlen(path) >= sizeof a.sun_path) {
        fprintf(stderr, "motor_ctrl: plant path too long: %s\n", path);
        exit(2);
    }
    strcpy(a.sun_path, path);
    (void)unlink(path);
    if (bind(fd, (struct sockaddr *)&a, sizeof a) < 0 || listen(fd, 1) < 0) {
        die("bind/listen unix");
    }
    return fd;
}

static void send_plant_out(void)
{
    if (h.plant_fd < 0) {
        return;
    }
    uint8_t p[PLANT_OUT_LEN];
    plant_out_t rec = {.state = mc_state(), .faults = mc_faults(), .out_a = h.out_a, .out_b = h.out_b,
                       .uart_tx_total = (uint32_t)h.tx_total,
                       .time_us = h.out_time_us};
    plant_out_pack(p, &rec);
    if (h.clock == MODE_LOCKSTEP) {
        size_t off = 0;
        while (off < sizeof p) {
            ssize_t w = send(h.plant_fd, p + off, sizeof p - off, MSG_NOSIGNAL);
            if (w <= 0) {
                if (w < 0 && errno == EINTR) {
                    continue;
                }
                return; /* the read side reports the loss */
            }
            off += (size_t)w;
        }
    } else {
        (void)send(h.plant_fd, p, sizeof p, MSG_NOSIGNAL | MSG_DONTWAIT); /* a slow reader loses records */
    }
}

/* Take a PLANT_IN record's counts and battery voltage; returns the record for its times. */
static plant_in_t apply_plant_in(const uint8_t *p)
{
    plant_in_t rec;
    plant_in_parse(p, &rec);
    if (rec.kind == PLANT_KIND_STEP) {
        h.enc_a = rec.enc_a;
        h.enc_b = rec.enc_b;
        h.battery_mv = rec.battery_mv;
    }
    return rec;
}

static void shutdown_and_exit(int code)
{
    mc_shutdown();
    send_plant_out();
    tx_flush();
    slcan_flush();
    exit(code);
}

static void plant_lost(void)
{
    mc_fault_now(FAULT_PLANT_LOST);
    h.out_a = 0;
    h.out_b = 0;
    tx_flush();
    slcan_flush();
    fprintf(stderr, "motor_ctrl: plant port closed\n");
    exit(0);
}

/* ---- main loops --------------------------------------------------------------------------- */

static void can_service(void)
{
    if (bus_off_requested) {
        bus_off_requested = 0;
        slcan_bus_off(hal_millis(), SIM_BUS_OFF_MS);
    }
    slcan_service(hal_millis());
}

static void run_tick(void)
{
    can_service();
    mc_poll();
    mc_tick();
    send_plant_out();
}

/* Lockstep: the simulator owns time. Each STEP: wait for the link bytes it announced, run the
 * 1 kHz ticks up to its time, answer PLANT_OUT. */
static void run_lockstep(void)
{
    uint64_t next_tick_us = 1000;
    for (;;) {
        size_t got = 0;
        while (got < PLANT_IN_LEN) {
            ssize_t r = read(h.plant_fd, h.plant_in + got, PLANT_IN_LEN - got);
            if (stop_requested) {
                shutdown_and_exit(0);
            }
            if (r == 0) {
                plant_lost();
            }
            if (r < 0) {
                if (errno == EINTR) {
                    continue;
                }
                plant_lost();
            }
            got += (size_t)r;
        }
        plant_in_t rec = apply_plant_in(h.plant_in);
        uint64_t target = rec.time_us;
        uint32_t want_rx = rec.link_rx_total;

        if (h.uart_listen_fd >= 0 && h.uart_fd < 0) {
            uart_accept();              /* TCP UART: take a waiting client (non-blocking) */
        }
        uart_pump();
        slcan_pump();
        /* link_rx_total counts what the computer wrote to the UART plus the slcan pty */
        uint64_t deadline = mono_ns() + (uint64_t)LOCKSTEP_RX_WAIT_MS * 1000000u;
        while (h.rx_total + slcan_rx_total() < want_rx && mono_ns() < deadline && !stop_requested) {
            struct pollfd pfd[2] = {{.fd = h.uart_fd >= 0 ? h.uart_fd : h.uart_listen_fd, .events = POLLIN},
                                    {.fd = slcan_fd(), .events = POLLIN}};
            (void)poll(pfd, 2, 10);
            if (h.uart_fd < 0 && h.uart_listen_fd >= 0) {
                uart_accept();
            }
            uart_pump();
            slcan_pump();
        }
        if (h.rx_total + slcan_rx_total() < want_rx) {
            fprintf(stderr, "motor_ctrl: lockstep: %llu of %u link bytes after %d ms\n",
                    (unsigned long long)(h.rx_total + slcan_rx_total()), want_rx, LOCKSTEP_RX_WAIT_MS);
        }
        while (next_tick_us <= target) {
            h.virt_us = next_tick_us;
            can_service();
            mc_poll();
            mc_tick();
            next_tick_us += 1000u;
        }
        if (target > h.virt_us) {
            h.virt_us = target;
        }
        tx_flush();                     /* first: PLANT_OUT's uart_tx_total counts these bytes */
        slcan_flush();
        send_plant_out();
        if (stop_requested) {
            shutdown_and_exit(0);
        }
    }
}

static void plant_read_realtime(void)
{
    for (;;) {
        ssize_t r = recv(h.plant_fd, h.plant_in + h.plant_in_len, PLANT_IN_LEN - h.plant_in_len,
                         MSG_DONTWAIT);
        if (r == 0) {
            plant_lost();
        }
        if (r < 0) {
            if (errno == EAGAIN || errno == EWOULDBLOCK || errno == EINTR) {
                return;
            }
            plant_lost();
        }
        h.plant_in_len += (size_t)r;
        if (h.plant_in_len == PLANT_IN_LEN) {
            (void)apply_plant_in(h.plant_in);
            h.plant_in_len = 0;
        }
    }
}

static void run_realtime(void)
{
    uint64_t next_tick_us = 1000;
    for (;;) {
        if (stop_requested) {
            shutdown_and_exit(0);
        }
        struct pollfd pfd[4];
        nfds_t n = 0;
        int i_can = -1;
        int i_uart = -1;
        int i_listen = -1;
        int i_plant = -1;
        if (h.uart_fd >= 0) {
            i_uart = (int)n;
            pfd[n++] = (struct pollfd){.fd = h.uart_fd, .events = (short)(POLLIN | (h.tx_len ? POLLOUT : 0))};
        }
        if (h.uart_listen_fd >= 0) {
            i_listen = (int)n;
            pfd[n++] = (struct pollfd){.fd = h.uart_listen_fd, .events = POLLIN};
        }
        if (h.plant_fd >= 0) {
            i_plant = (int)n;
            pfd[n++] = (struct pollfd){.fd = h.plant_fd, .events = POLLIN};
        }
        if (slcan_fd() >= 0) {
            i_can = (int)n;
            pfd[n++] = (struct pollfd){.fd = slcan_fd(), .events = (short)(POLLIN | (slcan_tx_pending() ? POLLOUT : 0))};
        }
        uint64_t now = hal_micros();
        int timeout = next_tick_us > now ? (int)((next_tick_us - now + 999u) / 1000u) : 0;
        if (poll(pfd, n, timeout) < 0 && errno != EINTR) {
            die("poll");
        }
        if (i_uart >= 0 && (pfd[i_uart].revents & (POLLIN | POLLHUP | POLLERR))) {
            uart_pump();
        }
        if (i_uart >= 0 && (pfd[i_uart].revents & POLLOUT)) {
            tx_flush();
        }
        if (i_listen >= 0 && (pfd[i_listen].revents & POLLIN)) {
            uart_accept();
        }
        if (i_can >= 0 && (pfd[i_can].revents & POLLIN)) {
            slcan_pump();
        }
        if (i_can >= 0 && (pfd[i_can].revents & POLLOUT)) {
            slcan_flush();
        }
        if (i_plant >= 0 && (pfd[i_plant].revents & (POLLIN | POLLHUP | POLLERR))) {
            plant_read_realtime();
        }
        now = hal_micros();
        if (now >= next_tick_us) {
            if (now - next_tick_us > 50000u) {
                next_tick_us = now - now % 1000u; /* stalled (debugger, overload): do not replay */
            }
            while (next_tick_us <= now) {
                run_tick();
                next_tick_us += 1000u;
            }
        }
    }
}

static void on_sigusr1(int sig)
{
    (void)sig;
    bus_off_requested = 1;
}

static void on_sigterm(int sig)
{
    (void)sig;
    stop_requested = 1;
}

int main(int argc, char **argv)
{
    const char *uart = NULL;
    const char *plant = NULL;
    const char *clock_s = "realtime";
    const char *drive_s = "differential";
    const char *can = NULL;
    long can_node = 1;
    for (int i = 1; i < argc; i++) {
        if (i + 1 >= argc) {
            usage();
        }
        if (strcmp(argv[i], "--uart") == 0) {
            uart = argv[++i];
        } else if (strcmp(argv[i], "--plant") == 0) {
            plant = argv[++i];
        } else if (strcmp(argv[i], "--clock") == 0) {
            clock_s = argv[++i];
        } else if (strcmp(argv[i], "--drive") == 0) {
            drive_s = argv[++i];
        } else if (strcmp(argv[i], "--can-slcan") == 0) {
            can = argv[++i];
        } else if (strcmp(argv[i], "--can-node") == 0) {
            char *end;
            can_node = strtol(argv[++i], &end, 10);
            if (*end != '\0' || can_node < 1 || can_node > 15) {
                usage();
            }
        } else {
            usage();
        }
    }
    if (uart == NULL || plant == NULL) {
        usage();
    }
    if (strcmp(clock_s, "realtime") == 0) {
        h.clock = MODE_REALTIME;
    } else if (strcmp(clock_s, "lockstep") == 0) {
        h.clock = MODE_LOCKSTEP;
    } else {
        usage();
    }
    uint8_t drive;
    if (strcmp(drive_s, "differential") == 0) {
        drive = DRIVE_DIFFERENTIAL;
    } else if (strcmp(drive_s, "ackermann") == 0) {
        drive = DRIVE_ACKERMANN;
    } else {
        usage();
        return 2;
    }
    if (h.clock == MODE_LOCKSTEP && strcmp(plant, "none") == 0) {
        fprintf(stderr, "motor_ctrl: --clock lockstep needs a plant port\n");
        return 2;
    }

    struct sigaction sa;
    memset(&sa, 0, sizeof sa);
    sa.sa_handler = on_sigterm; /* no SA_RESTART: a blocking read returns EINTR */
    sigaction(SIGTERM, &sa, NULL);
    sigaction(SIGINT, &sa, NULL);
    struct sigaction su;
    memset(&su, 0, sizeof su);
    su.sa_handler = on_sigusr1;
    su.sa_flags = SA_RESTART;
    sigaction(SIGUSR1, &su, NULL);
    signal(SIGPIPE, SIG_IGN);

    h.uart_fd = -1;
    h.uart_slave_fd = -1;
    h.uart_listen_fd = -1;
    h.plant_fd = -1;
    h.battery_mv = 12000;

    if (strncmp(uart, "pty:", 4) == 0) {
        open_pty(uart + 4);
    } else if (strncmp(uart, "tcp:", 4) == 0) {
        int port;
        h.uart_listen_fd = listen_tcp(uart + 4, &port);
        set_nonblock(h.uart_listen_fd);
        printf("uart socket://127.0.0.1:%d\n", port);
    } else {
        usage();
    }
    if (can != NULL) {
        if (strncmp(can, "pty:", 4) != 0) {
            usage();
        }
        slcan_open_pty(can + 4);            /* prints "can <pty slave>" */
    }

    int plant_listen = -1;
    if (strncmp(plant, "unix:", 5) == 0) {
        plant_listen = listen_unix(plant + 5);
        printf("plant unix:%s\n", plant + 5);
    } else if (strncmp(plant, "tcp:", 4) == 0) {
        int port;
        plant_listen = listen_tcp(plant + 4, &port);
        printf("plant tcp:127.0.0.1:%d\n", port);
    } else if (strcmp(plant, "none") != 0) {
        usage();
    }
    fflush(stdout);

    if (plant_listen >= 0) {
        for (;;) {
            h.plant_fd = accept(plant_listen, NULL, NULL);
            if (h.plant_fd >= 0) {
                break;
            }
            if (errno != EINTR) {
                die("accept plant");
            }
            if (stop_requested) {
                return 0;
            }
        }
        close(plant_listen);
        int one = 1;
        (void)setsockopt(h.plant_fd, IPPROTO_TCP, TCP_NODELAY, &one, sizeof one);
    }

    h.t0_ns = mono_ns();
    hal_init();
    if (can != NULL) {
        mc_can_enable((uint8_t)can_node);
    }
    mc_init(BOARD_HOST, drive);
    tx_flush();
    slcan_flush();
    if (h.clock == MODE_LOCKSTEP) {
        run_lockstep();
    } else {
        run_realtime();
    }
    return 0;
}
