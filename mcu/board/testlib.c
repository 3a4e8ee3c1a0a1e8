/* Test board: the portable core as a shared library for the ctypes tests (tests/test_mcu_core.py).
 * The "hardware" is a set of variables the test sets and reads through the tb_* functions: a
 * virtual clock, encoder counts, battery voltage, captured UART output and the last outputs. */
#include <string.h>

#include "../hal.h"
#include "../motor_ctrl.h"

#define TB_TX_CAP 65536u
#define TB_RX_CAP 65536u

static uint64_t now_us;
static int32_t enc[2];
static uint16_t battery = 12000;
static int16_t outs[2];
static uint8_t out_config;
static uint8_t tx[TB_TX_CAP];
static size_t tx_len;
static uint8_t rx[TB_RX_CAP];
static size_t rx_len;
static size_t rx_pos;
static uint32_t iwdg_kicks;
static bool iwdg_boot;
static bool can_off;
static uint32_t bootloader_calls;

void hal_init(void) {}

size_t hal_uart_read(uint8_t *buf, size_t cap)
{
    size_t n = rx_len - rx_pos;
    if (n > cap) {
        n = cap;
    }
    memcpy(buf, rx + rx_pos, n);
    rx_pos += n;
    if (rx_pos == rx_len) {
        rx_pos = rx_len = 0;
    }
    return n;
}

size_t hal_uart_write(const uint8_t *buf, size_t len)
{
    if (len > TB_TX_CAP - tx_len) {
        return 0;
    }
    memcpy(tx + tx_len, buf, len);
    tx_len += len;
    return len;
}

/* CAN: frames the core sent are captured, frames a test pushed are received (tests/test_can_mcu.py) */
#define TB_CAN_CAP 1024u
typedef struct {
    uint32_t id;
    uint8_t len;
    uint8_t data[8];
} tb_can_frame_t;
static tb_can_frame_t can_tx[TB_CAN_CAP];
static size_t can_tx_len;
static tb_can_frame_t can_rx[TB_CAN_CAP];
static size_t can_rx_len;
static size_t can_rx_pos;
static uint8_t can_tec;
static uint8_t can_rec;
static uint16_t can_bus_offs;

bool hal_can_send(uint32_t id, const uint8_t *data, uint8_t len)
{
    if (can_off || can_tx_len >= TB_CAN_CAP || len > 8u) {
        return false;
    }
    can_tx[can_tx_len].id = id;
    can_tx[can_tx_len].len = len;
    memcpy(can_tx[can_tx_len].data, data, len);
    can_tx_len++;
    return true;
}

bool hal_can_recv(uint32_t *id, uint8_t *data, uint8_t *len)
{
    if (can_rx_pos == can_rx_len) {
        can_rx_pos = can_rx_len = 0;
        return false;
    }
    *id = can_rx[can_rx_pos].id;
    *len = can_rx[can_rx_pos].len;
    memcpy(data, can_rx[can_rx_pos].data, *len);
    can_rx_pos++;
    return true;
}

void hal_can_counters(uint8_t *tec, uint8_t *rec, uint16_t *bus_offs)
{
    *tec = can_tec;
    *rec = can_rec;
    *bus_offs = can_bus_offs;
}

bool hal_can_bus_off(void) { return can_off; }
void hal_outputs_config(uint8_t drive_type) { out_config = drive_type; }

void hal_outputs_write(int16_t out_a, int16_t out_b)
{
    outs[0] = out_a;
    outs[1] = out_b;
}

void hal_encoders_read(int32_t *enc_a, int32_t *enc_b)
{
    *enc_a = enc[0];
    *enc_b = enc[1];
}

uint16_t hal_battery_mv(void) { return battery; }
uint32_t hal_millis(void) { return (uint32_t)(now_us / 1000u); }
uint64_t hal_micros(void) { return now_us; }
void hal_iwdg_kick(void) { iwdg_kicks++; }
bool hal_reset_was_iwdg(void) { return iwdg_boot; }
void hal_enter_bootloader(void) { bootloader_calls++; }

/* ---- test controls ---------------------------------------------------------------------- */

/* Reset the fake hardware (clock 0, encoders 0, 12 V, empty buffers). */
void tb_reset(void)
{
    now_us = 0;
    enc[0] = enc[1] = 0;
    battery = 12000;
    outs[0] = outs[1] = 0;
    tx_len = rx_len = rx_pos = 0;
    iwdg_kicks = 0;
    iwdg_boot = false;
    can_off = false;
    bootloader_calls = 0;
    can_tx_len = can_rx_len = can_rx_pos = 0;
    can_tec = can_rec = 0;
    can_bus_offs = 0;
    mc_can_enable(0);
}

void tb_set_time_us(uint64_t t) { now_us = t; }
uint64_t tb_time_us(void) { return now_us; }
void tb_set_encoders(int32_t a, int32_t b) { enc[0] = a; enc[1] = b; }
void tb_set_battery(uint16_t mv) { battery = mv; }
void tb_set_iwdg_boot(bool v) { iwdg_boot = v; }
void tb_set_can_bus_off(bool v) { can_off = v; }
uint32_t tb_iwdg_kicks(void) { return iwdg_kicks; }
uint32_t tb_bootloader_calls(void) { return bootloader_calls; }
uint8_t tb_out_config(void) { return out_config; }
int16_t tb_out(int i) { return outs[i ? 1 : 0]; }

/* Queue one received CAN frame for the next mc_poll (len <= 8). Returns false when full. */
bool tb_can_push(uint32_t id, const uint8_t *data, uint8_t len)
{
    if (can_rx_len >= TB_CAN_CAP || len > 8u) {
        return false;
    }
    can_rx[can_rx_len].id = id;
    can_rx[can_rx_len].len = len;
    memcpy(can_rx[can_rx_len].data, data, len);
    can_rx_len++;
    return true;
}

/* Take the oldest captured CAN frame: returns its length, -1 when none (data: 8 bytes). */
int tb_can_take(uint32_t *id, uint8_t *data)
{
    if (can_tx_len == 0u) {
        return -1;
    }
    *id = can_tx[0].id;
    int n = can_tx[0].len;
    memcpy(data, can_tx[0].data, (size_t)n);
    memmove(can_tx, can_tx + 1, (can_tx_len - 1u) * sizeof can_tx[0]);
    can_tx_len--;
    return n;
}

void tb_set_can_counters(uint8_t tec, uint8_t rec, uint16_t bus_offs)
{
    can_tec = tec;
    can_rec = rec;
    can_bus_offs = bus_offs;
}

/* Queue link bytes for the next mc_poll. Returns bytes accepted. */
size_t tb_rx_push(const uint8_t *data, size_t len)
{
    if (len > TB_RX_CAP - rx_len) {
        len = TB_RX_CAP - rx_len;
    }
    memcpy(rx + rx_len, data, len);
    rx_len += len;
    return len;
}

/* Take the captured UART output (up to cap bytes); the rest stays queued. */
size_t tb_tx_take(uint8_t *buf, size_t cap)
{
    size_t n = tx_len < cap ? tx_len : cap;
    memcpy(buf, tx, n);
    memmove(tx, tx + n, tx_len - n);
    tx_len -= n;
    return n;
}

/* Advance the clock one millisecond at a time, running mc_poll + mc_tick at each step. */
void tb_run_ms(uint32_t ms)
{
    for (uint32_t i = 0; i < ms; i++) {
        now_us += 1000u;
        mc_poll();
        mc_tick();
    }
}
