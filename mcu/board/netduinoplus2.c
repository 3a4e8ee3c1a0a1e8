/* The plant port on USART2: QEMU netduinoplus2 (QEMU's serial1) and the HIL build for a real
 * STM32F405 board (-DBOARD_HIL: USART2 on PA2/PA3 at PLANT_BAUD, TIM2 on the chip's clock).
 *
 * The rest of the board is board/stm32f405.c built with -DBOARD_QEMU or -DBOARD_HIL (see there). QEMU models no
 * pins, no encoder mode and no ADC input worth reading, so the outputs, encoder counts and battery
 * voltage travel over USART2 instead, as the records PLANT_IN / PLANT_OUT of docs/protocol.md:
 *
 *   wire:  COBS(record | crc16:u16 LE) 0x00       crc = CRC-16/CCITT-FALSE over the record
 *
 * PLANT_IN (32-byte record, 36 bytes on the wire) sets the encoder counts and battery voltage;
 * PLANT_OUT (24 bytes, 28 on the wire) follows every 1 kHz control tick. A frame of the wrong length,
 * CRC or kind is counted (plant_bad) and dropped; the decoder resynchronises at the next 0x00.
 * Once a PLANT_IN has arrived, QEMU_PLANT_TIMEOUT_MS without one latches PLANT_LOST (outputs zero):
 * the guest cannot see the simulator's socket close, so silence stands for it.
 *
 * Encoder counts: a real encoder counter moves continuously, but PLANT_IN records arrive every few
 * ms with jitter (QEMU hands the guest ~15 kB/s), which would turn the core's 20 ms speed window into
 * noise. When PLANT_IN carries the simulator's sample time (time_us, realtime: its monotonic clock in
 * us; 0 = not given), the counts are read as at the current time: the last record's counts plus the
 * rate between the last two records times the age of the sample, for at most
 * QEMU_PLANT_EXTRAP_MAX_US (a simulator stalled longer than that shows as a wheel standing still). The age uses the smallest (arrival - sample time) seen as the clock
 * offset, so the delivery's varying delay cancels (both clocks are the host's monotonic clock under
 * QEMU: the offset is constant; it relaxes upward by 1 us per record to follow a change). "Current"
 * is the tick's own time (tick k at k ms): when the host delays the guest and ticks run late back
 * to back, each still reads the counts of its millisecond, as a chip's hardware counter would have.
 *
 * QEMU's USART sends a byte at once on a DR write and raises no TXE interrupt: TX is polled. RX is
 * by interrupt into a ring (QEMU hands over the next byte only after DR was read: no overruns). */
#include <stdbool.h>
#include <stdint.h>
#include <string.h>

#include "../cobs.h"
#include "../hal.h"
#include "../motor_ctrl.h"
#include "../protocol.h"
#include "netduinoplus2.h"
#include "plant.h"
#include "stm32f405_regs.h"

#define USART2_BASE     0x40004400u
#define RCC_APB1_USART2 (1u << 17)
#define APB1_HZ         42000000u
#ifdef BOARD_QEMU
#define PLANT_BAUD      115200u     /* QEMU ignores the rate; set as on a real chip */
#define TIM_CLK_HZ      1000000000u /* QEMU 7.2 clocks its STM32 timers at 1 GHz (the model's default) */
#else
/* The HIL build on a real chip: a PLANT_OUT (28 bytes on the wire) every millisecond needs more than
 * 280 kbit/s; 921600 (BRR 46: 913 kbit/s, -0.9 %) leaves room for PLANT_IN. TIM2 runs on the APB1
 * timer clock, 2 x 42 MHz. */
#define PLANT_BAUD      921600u
#define TIM_CLK_HZ      84000000u
#endif

#define PLANT_IN_ENC    COBS_ENCODE_MAX(PLANT_IN_LEN + 2u)   /* COBS of record + crc */
#define PLANT_OUT_WIRE  COBS_WIRE_MAX(PLANT_OUT_LEN + 2u)    /* ... and the 0x00 */
#define PLANT_RX_SIZE   256u                         /* power of two: index mask */

void USART2_IRQHandler(void);

static volatile uint8_t rx_buf[PLANT_RX_SIZE];
static volatile uint16_t rx_head;   /* written by the ISR */
static volatile uint16_t rx_tail;   /* written by the main loop */
static volatile uint32_t rx_overruns;

static struct {
    uint8_t enc[PLANT_IN_ENC];      /* encoded bytes of the frame in progress */
    uint8_t n;
    bool overflow;
    int32_t enc_a;
    int32_t enc_b;
    uint16_t battery_mv;
    int16_t out_a;
    int16_t out_b;
    uint64_t out_time_us;
    float rate_a;                   /* ticks per us between the last two records (0: unknown) */
    float rate_b;
    uint64_t t_sim_us;              /* the last record's sample time (simulator clock) */
    int64_t offset_us;              /* min (arrival - sample time): the clocks' offset + least delay */
    bool offset_known;
    uint64_t tick_us;               /* the nominal time of the control tick being run */
    uint64_t extrap_us;             /* how far past arrival to extrapolate */
    bool seen;                      /* a valid PLANT_IN has arrived */
    bool lost;                      /* PLANT_LOST raised for the current silence */
    uint32_t last_in_ms;
    uint32_t frames_in;
    uint32_t bad;                   /* frames dropped: length, CRC or kind */
} pl;

void USART2_IRQHandler(void)
{
    uint32_t sr = USART_SR(USART2_BASE);
    if (sr & (USART_SR_RXNE | USART_SR_ORE)) {
        uint8_t b = (uint8_t)USART_DR(USART2_BASE);
        uint16_t next = (uint16_t)((rx_head + 1u) & (PLANT_RX_SIZE - 1u));
        if (next != rx_tail) {
            rx_buf[rx_head] = b;
            rx_head = next;
        } else {
            rx_overruns++; /* the frame loses a byte; its CRC check counts it */
        }
    }
}

/* The clock: TIM2 free-running at 1 MHz (QEMU computes CNT from its own clock, so it does not drift
 * when the host delays the guest; measured: its timer clock is 1 GHz, not the chip's 84 MHz),
 * extended to 64 bit here; SysTick calls this every millisecond, far inside the 71-minute wrap.
 * (A starved QEMU process shows as late ticks that then catch up, as on a busy chip; QMP stop/cont
 * need no care: QEMU's virtual clock stops with the guest.)
 * Hold: a PLANT_IN with hold_ms != 0 (offset 28) lets the clock run up to that millisecond and
 * stop there until a later record moves it on; the control ticks, the command watchdog and the
 * plant-loss timer all stand still meanwhile. A simulator slower than realtime paces the firmware
 * with it this way (hil_sim run --mcu qemu), so its lateness never reaches the MCU as lost time. */
static uint32_t clock_last;
static uint64_t clock_high;
static uint64_t clock_skew;      /* time held at a grant (hold_ms), not counted */
static uint64_t clock_out_last;  /* the last time returned: the clock never goes back */
static volatile uint32_t clock_hold_ms; /* PLANT_IN hold_ms: the clock stops there (0: runs free) */

static void clock_init(void)
{
    TIM_CR1(TIM2_BASE) = 0u;
    TIM_SMCR(TIM2_BASE) = 0u;      /* board/stm32f405.c set encoder mode: internal clock instead */
    TIM_PSC(TIM2_BASE) = TIM_CLK_HZ / 1000000u - 1u;
    TIM_ARR(TIM2_BASE) = 0xFFFFFFFFu;
    TIM_EGR(TIM2_BASE) = TIM_EGR_UG;
    TIM_CNT(TIM2_BASE) = 0u;
    clock_last = 0u;
    clock_high = 0u;
    clock_skew = 0u;
    clock_out_last = 0u;
    clock_hold_ms = 0u;
    TIM_CR1(TIM2_BASE) = TIM_CR1_CEN;
}

uint64_t qemu_clock_us(void)
{
    uint32_t primask;
    __asm volatile("mrs %0, primask\n\tcpsid i" : "=r"(primask) : : "memory");
    uint32_t cnt = TIM_CNT(TIM2_BASE);
    if (cnt < clock_last) {
        clock_high += 1ull << 32;
    }
    clock_last = cnt;
    uint64_t raw = clock_high | cnt;
    uint64_t us = raw - clock_skew;
    uint32_t hold = clock_hold_ms;
    if (hold != 0u) {
        uint64_t h = (uint64_t)hold * 1000u;
        if (h < clock_out_last) {
            h = clock_out_last;
        }
        if (us > h) {
            clock_skew += us - h;   /* held: the time past the grant does not count */
            us = h;
        }
    }
    clock_out_last = us;
    __asm volatile("msr primask, %0" : : "r"(primask) : "memory");
    return us;
}

void qemu_plant_init(void)
{
    clock_init();
    memset(&pl, 0, sizeof pl);
    pl.battery_mv = 12000u;
    RCC_APB1ENR |= RCC_APB1_USART2;
    USART_BRR(USART2_BASE) = (APB1_HZ + PLANT_BAUD / 2u) / PLANT_BAUD;
    USART_CR2(USART2_BASE) = 0u;
    USART_CR3(USART2_BASE) = 0u;
    USART_CR1(USART2_BASE) = USART_CR1_UE | USART_CR1_TE | USART_CR1_RE | USART_CR1_RXNEIE;
    NVIC_ISER(IRQ_USART2 / 32u) = 1u << (IRQ_USART2 % 32u);
}

static void frame_done(void)
{
    uint8_t raw[PLANT_IN_LEN + 2u];
    cobs_result_t r = {0u, COBS_MALFORMED};
    if (!pl.overflow) {
        r = cobs_decode(raw, sizeof raw, pl.enc, pl.n);
    }
    pl.n = 0;
    pl.overflow = false;
    if (r.status != COBS_OK || r.len != sizeof raw
        || proto_crc16(0xFFFFu, raw, PLANT_IN_LEN) != proto_get_u16(&raw[PLANT_IN_LEN])
        || raw[PLANT_IN_KIND] != PLANT_KIND_STEP) {
        pl.bad++;
        return;
    }
    plant_in_t rec;
    plant_in_parse(raw, &rec);
    int32_t a = rec.enc_a;
    int32_t b = rec.enc_b;
    uint64_t t = rec.time_us;
    pl.frames_in++;
    clock_hold_ms = rec.hold_ms;
    pl.last_in_ms = hal_millis();
    if (pl.seen && t != 0u && t == pl.t_sim_us) {
        return; /* a keepalive repeat of the last record: nothing new to learn from it */
    }
    uint64_t gap = t - pl.t_sim_us;
    if (pl.seen && t != 0u && pl.t_sim_us != 0u && t > pl.t_sim_us && gap < 100000u) {
        pl.rate_a = (float)(int32_t)((uint32_t)a - (uint32_t)pl.enc_a) / (float)gap;
        pl.rate_b = (float)(int32_t)((uint32_t)b - (uint32_t)pl.enc_b) / (float)gap;
        pl.extrap_us = QEMU_PLANT_EXTRAP_MAX_US; /* covers a simulator that stalls a few ms */
    } else {
        pl.rate_a = pl.rate_b = 0.0f;
        pl.extrap_us = 0u;
    }
    pl.t_sim_us = t;
    int64_t off = (int64_t)(hal_micros() - t);
    if (!pl.offset_known || off < pl.offset_us) {
        pl.offset_us = off;
        pl.offset_known = true;
    } else {
        pl.offset_us++;
    }
    pl.enc_a = a;
    pl.enc_b = b;
    pl.battery_mv = rec.battery_mv;
    pl.seen = true;
    pl.lost = false;
}

void qemu_plant_poll(void)
{
    uint16_t tail = rx_tail;
    while (tail != rx_head) {
        uint8_t b = rx_buf[tail];
        tail = (uint16_t)((tail + 1u) & (PLANT_RX_SIZE - 1u));
        if (b == 0u) {
            if (pl.n > 0u || pl.overflow) {
                frame_done();
            }
        } else if (pl.n < sizeof pl.enc) {
            pl.enc[pl.n++] = b;
        } else {
            pl.overflow = true;
        }
    }
    rx_tail = tail;
    if (pl.seen && !pl.lost && hal_millis() - pl.last_in_ms > QEMU_PLANT_TIMEOUT_MS) {
        pl.lost = true;
        mc_fault_now(FAULT_PLANT_LOST); /* latched; outputs zero at once */
    }
}

void qemu_plant_outputs(int16_t out_a, int16_t out_b)
{
    pl.out_a = out_a;
    pl.out_b = out_b;
    pl.out_time_us = hal_micros();
}

void qemu_plant_send(void)
{
    uint8_t raw[PLANT_OUT_LEN + 2u];
    uint8_t wire[PLANT_OUT_WIRE];
    plant_out_t rec = {.state = mc_state(), .faults = mc_faults(), .out_a = pl.out_a, .out_b = pl.out_b,
                       .time_us = pl.out_time_us};
    plant_out_pack(raw, &rec);
    proto_put_u16(&raw[PLANT_OUT_LEN], proto_crc16(0xFFFFu, raw, PLANT_OUT_LEN));
    cobs_result_t r = cobs_encode(wire, sizeof wire - 1u, raw, sizeof raw);
    wire[r.len] = 0u;
    size_t n = r.len + 1u;
    for (size_t i = 0; i < n; i++) {
#ifndef BOARD_QEMU
        while (!(USART_SR(USART2_BASE) & USART_SR_TXE)) {
            /* a real USART: ~0.3 ms per record at PLANT_BAUD, inside the 1 ms tick */
        }
#endif
        USART_DR(USART2_BASE) = wire[i]; /* QEMU: sent at once, TXE always set */
    }
}

void qemu_plant_encoders(int32_t *enc_a, int32_t *enc_b)
{
    int64_t lim = (int64_t)pl.extrap_us;
    int64_t age = (int64_t)(pl.tick_us - pl.t_sim_us) - pl.offset_us;  /* us since the sample */
    age = age > lim ? lim : (age < -lim ? -lim : age);                   /* < 0: a late tick */
    *enc_a = (int32_t)((uint32_t)pl.enc_a + (uint32_t)(int32_t)(pl.rate_a * (float)age));
    *enc_b = (int32_t)((uint32_t)pl.enc_b + (uint32_t)(int32_t)(pl.rate_b * (float)age));
}

void qemu_plant_tick(uint32_t tick_ms)
{
    pl.tick_us = (uint64_t)tick_ms * 1000u; /* wraps after 49 days, as the tick counter does */
}

uint16_t qemu_plant_battery_mv(void) { return pl.battery_mv; }
