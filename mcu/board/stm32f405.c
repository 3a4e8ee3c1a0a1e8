/* STM32F405 board (register level, own definitions in stm32f405_regs.h).
 *
 * Clock   HSE 8 MHz -> PLL (M 8, N 336, P 2, Q 7) = 168 MHz SYSCLK; AHB 168, APB1 42, APB2 84 MHz
 *         (timer clocks: APB1 84 MHz, APB2 168 MHz). Falls back to HSI if the HSE never starts.
 * UART    USART1 PA9 TX / PA10 RX (AF7), 115200 8N1, RX and TX by interrupt into ring buffers.
 * Outputs TIM1 CH1 PE9 / CH2 PE11 (AF1). Differential: 20 kHz PWM, duty = |out| permille,
 *         direction pins PE8 (left) / PE10 (right). Ackermann: 50 Hz, 1 us resolution, CH1 servo,
 *         CH2 ESC; pulse width = out in us (0 = no pulse).
 * Encoder TIM2 (PA15/PB3, AF1) left, TIM5 (PA0/PA1, AF2) right: 32-bit counters, x4 quadrature.
 * Battery ADC1 IN10 on PC0 through a 10k:1k divider (BATTERY_DIVIDER), one conversion per tick.
 * Clock   SysTick 1 kHz; the main loop runs one control tick per SysTick.
 * IWDG    LSI 32 kHz / 32, reload 100 -> about 100 ms; reloaded only by the control tick.
 * Boot    ENTER_BOOTLOADER: a magic word in .noinit + software reset; the reset handler jumps to
 *         the ROM bootloader at 0x1FFF0000 before anything (the IWDG included) is started.
 *
 * Two variants reuse this file with the plant port (BOARD_PLANT_PORT): outputs, encoder counts and
 * battery travel over USART2 as PLANT_IN/PLANT_OUT records (board/netduinoplus2.c, docs/qemu.md),
 * and the milliseconds come from TIM2 so that a simulator can hold the clock at a grant:
 *   QEMU netduinoplus2 (make netduinoplus2, -DBOARD_QEMU): also BOARD_EMULATED: no waiting on RCC
 *     ready bits (RCC is not emulated), no GPIO/IWDG set-up, polled UART TX (QEMU raises no TXE
 *     interrupt), no CAN;
 *   the HIL build for a real STM32F405 board (make hil, -DBOARD_HIL): the chip's clocks, pins,
 *     IWDG and CAN as the stm32f405 build, USART2 on PA2 (TX) / PA3 (RX) at PLANT_BAUD
 *     (docs/hil.md "With your board"). */
#include <stdbool.h>
#include <stdint.h>
#include <string.h>

#include "../hal.h"
#include "../motor_ctrl.h"
#include "../params.h"
#include "stm32f405_regs.h"
#ifdef BOARD_QEMU
#define BOARD_EMULATED 1
#define BOARD_PLANT_PORT 1
#endif
#ifdef BOARD_HIL
#define BOARD_PLANT_PORT 1
#endif
#ifdef BOARD_PLANT_PORT
#include "netduinoplus2.h"
#endif

#ifndef BOARD_ID
#define BOARD_ID BOARD_STM32F405
#endif

#define SYSCLK_HZ        168000000u
#define APB2_HZ          84000000u
#define TIM1_CLK_HZ      168000000u
#define UART_BAUD        115200u
#define PWM_HZ           20000u
#define PWM_ARR          (TIM1_CLK_HZ / PWM_HZ - 1u)  /* 8399 */
#define SERVO_ARR        19999u                        /* 1 MHz / 20000 = 50 Hz */
#define SERVO_PSC        (TIM1_CLK_HZ / 1000000u - 1u)
#define IWDG_RELOAD      100u
#define BATTERY_DIVIDER  11u                           /* (10k + 1k) / 1k */
#define ADC_VREF_MV      3300u
#define RCC_WAIT_LOOPS   200000u

#define RX_SIZE 256u  /* powers of two: index masks */
#define TX_SIZE 512u

void stm32_request_bootloader(void);
void SysTick_Handler(void);
void USART1_IRQHandler(void);

static volatile uint32_t ms_ticks;
static volatile uint8_t rx_buf[RX_SIZE];
static volatile uint16_t rx_head;    /* written by the ISR */
static volatile uint16_t rx_tail;    /* written by the main loop */
static volatile uint32_t rx_overruns;
static volatile uint8_t tx_buf[TX_SIZE];
static volatile uint16_t tx_head;    /* written by the main loop */
static volatile uint16_t tx_tail;    /* written by the ISR */
static bool iwdg_boot;
static uint8_t out_mode;
static uint16_t battery_mv;

/* ---- interrupts: only move bytes and count ----------------------------------------------- */

void SysTick_Handler(void)
{
#ifndef BOARD_PLANT_PORT
    ms_ticks++;
#else
    /* QEMU delivers SysTick late (and loses periods) when the host is busy: the milliseconds come
     * from a free-running 1 MHz TIM2 that QEMU derives from its clock, so uptime follows wall time
     * and the main loop catches up on late ticks one by one, as on a busy chip. */
    ms_ticks = (uint32_t)(qemu_clock_us() / 1000u);
#endif
}

void USART1_IRQHandler(void)
{
    uint32_t sr = USART_SR(USART1_BASE);
    if (sr & (USART_SR_RXNE | USART_SR_ORE)) {
        uint8_t b = (uint8_t)USART_DR(USART1_BASE); /* reading DR also clears ORE */
        if (sr & USART_SR_ORE) {
            rx_overruns++;
        }
        uint16_t next = (uint16_t)((rx_head + 1u) & (RX_SIZE - 1u));
        if (next != rx_tail) {
            rx_buf[rx_head] = b;
            rx_head = next;
        } else {
            rx_overruns++; /* ring full: the frame loses a byte, its CRC/COBS check counts it */
        }
    }
    if ((sr & USART_SR_TXE) && (USART_CR1(USART1_BASE) & USART_CR1_TXEIE)) {
        if (tx_tail != tx_head) {
            USART_DR(USART1_BASE) = tx_buf[tx_tail];
            tx_tail = (uint16_t)((tx_tail + 1u) & (TX_SIZE - 1u));
        } else {
            USART_CR1(USART1_BASE) &= ~USART_CR1_TXEIE;
        }
    }
}

/* ---- set-up ------------------------------------------------------------------------------ */

static void wait_set(volatile uint32_t *reg, uint32_t mask, uint32_t value)
{
#ifndef BOARD_EMULATED
    for (uint32_t i = 0; i < RCC_WAIT_LOOPS && (*reg & mask) != value; i++) {
    }
#else
    (void)reg;
    (void)mask;
    (void)value;
#endif
}

static void clock_init(void)
{
    RCC_APB1ENR |= RCC_APB1_PWR;
    PWR_CR |= PWR_CR_VOS;                          /* scale 1: needed for 168 MHz */
    FLASH_ACR = FLASH_ACR_PRFTEN | FLASH_ACR_ICEN | FLASH_ACR_DCEN | 5u; /* 5 wait states */

    RCC_CR |= RCC_CR_HSEON;
    wait_set(&RCC_CR, RCC_CR_HSERDY, RCC_CR_HSERDY);
    bool hse = (RCC_CR & RCC_CR_HSERDY) != 0u;
    /* PLL input 1 MHz: HSE 8 MHz / 8, or HSI 16 MHz / 16 */
    uint32_t m = hse ? 8u : 16u;
    RCC_PLLCFGR = m | (336u << 6) | (0u << 16) /* P = 2 */ | ((hse ? 1u : 0u) << 22) | (7u << 24);
    RCC_CFGR = (0u << 4) | (5u << 10) | (4u << 13);  /* AHB /1, APB1 /4, APB2 /2 */
    RCC_CR |= RCC_CR_PLLON;
    wait_set(&RCC_CR, RCC_CR_PLLRDY, RCC_CR_PLLRDY);
    RCC_CFGR = (RCC_CFGR & ~0x3u) | RCC_CFGR_SW_PLL;
    wait_set(&RCC_CFGR, RCC_CFGR_SWS_MASK, RCC_CFGR_SWS_PLL);
}

static void pin_mode(uint32_t port, uint32_t pin, uint32_t mode, uint32_t af)
{
    GPIO_MODER(port) = (GPIO_MODER(port) & ~(3u << (2u * pin))) | (mode << (2u * pin));
    GPIO_OSPEEDR(port) |= 2u << (2u * pin);
    if (mode == GPIO_MODE_AF) {
        volatile uint32_t *afr = pin < 8u ? &GPIO_AFRL(port) : &GPIO_AFRH(port);
        uint32_t sh = 4u * (pin & 7u);
        *afr = (*afr & ~(0xFu << sh)) | (af << sh);
    }
}

static void pins_init(void)
{
    RCC_AHB1ENR |= RCC_AHB1_GPIOA | RCC_AHB1_GPIOB | RCC_AHB1_GPIOC | RCC_AHB1_GPIOE;
#ifndef BOARD_EMULATED
    GPIO_BSRR(GPIOE_BASE) = (1u << (8u + 16u)) | (1u << (10u + 16u)); /* direction pins low */
    pin_mode(GPIOA_BASE, 9u, GPIO_MODE_AF, 7u);    /* USART1 TX */
    pin_mode(GPIOA_BASE, 10u, GPIO_MODE_AF, 7u);   /* USART1 RX */
    GPIO_PUPDR(GPIOA_BASE) |= 1u << (2u * 10u);    /* RX pull-up: an open line reads idle */
#ifdef BOARD_PLANT_PORT
    pin_mode(GPIOA_BASE, 2u, GPIO_MODE_AF, 7u);    /* USART2 TX: the plant port */
    pin_mode(GPIOA_BASE, 3u, GPIO_MODE_AF, 7u);    /* USART2 RX */
    GPIO_PUPDR(GPIOA_BASE) |= 1u << (2u * 3u);
#endif
    pin_mode(GPIOE_BASE, 9u, GPIO_MODE_AF, 1u);    /* TIM1 CH1 */
    pin_mode(GPIOE_BASE, 11u, GPIO_MODE_AF, 1u);   /* TIM1 CH2 */
    pin_mode(GPIOE_BASE, 8u, GPIO_MODE_OUT, 0u);   /* left direction */
    pin_mode(GPIOE_BASE, 10u, GPIO_MODE_OUT, 0u);  /* right direction */
    pin_mode(GPIOA_BASE, 15u, GPIO_MODE_AF, 1u);   /* TIM2 CH1 */
    pin_mode(GPIOB_BASE, 3u, GPIO_MODE_AF, 1u);    /* TIM2 CH2 */
    pin_mode(GPIOA_BASE, 0u, GPIO_MODE_AF, 2u);    /* TIM5 CH1 */
    pin_mode(GPIOA_BASE, 1u, GPIO_MODE_AF, 2u);    /* TIM5 CH2 */
    pin_mode(GPIOC_BASE, 0u, GPIO_MODE_AN, 0u);    /* ADC123 IN10 */
#else
    (void)pin_mode;
#endif
}

static void uart_init(void)
{
    RCC_APB2ENR |= RCC_APB2_USART1;
    /* oversampling by 16: BRR = fck / baud in 12.4 fixed point, rounded */
    USART_BRR(USART1_BASE) = (APB2_HZ + UART_BAUD / 2u) / UART_BAUD;
    USART_CR2(USART1_BASE) = 0u;
    USART_CR3(USART1_BASE) = 0u;
    USART_CR1(USART1_BASE) = USART_CR1_UE | USART_CR1_TE | USART_CR1_RE | USART_CR1_RXNEIE;
    NVIC_ISER(IRQ_USART1 / 32u) = 1u << (IRQ_USART1 % 32u);
}

static void encoder_init(uint32_t tim)
{
    TIM_CR1(tim) = 0u;
    TIM_SMCR(tim) = 3u;            /* encoder mode 3: count on both edges of both inputs */
    TIM_CCMR1(tim) = (1u << 0) | (1u << 8) | (3u << 4) | (3u << 12); /* TI1/TI2, light filter */
    TIM_CCER(tim) = 0u;
    TIM_ARR(tim) = 0xFFFFFFFFu;    /* 32-bit timers (TIM2, TIM5) */
    TIM_CNT(tim) = 0u;
    TIM_CR1(tim) = TIM_CR1_CEN;
}

static void adc_init(void)
{
    RCC_APB2ENR |= RCC_APB2_ADC1;
    ADC_CCR = 1u << 16;            /* ADC clock APB2 / 4 = 21 MHz */
    ADC_CR1(ADC1_BASE) = 0u;       /* 12 bit */
    ADC_SMPR1(ADC1_BASE) = 7u;     /* channel 10: 480 cycles */
    ADC_SQR1(ADC1_BASE) = 0u;      /* one conversion */
    ADC_SQR3(ADC1_BASE) = 10u;     /* channel 10 */
    ADC_CR2(ADC1_BASE) = ADC_CR2_ADON;
}

static void iwdg_init(void)
{
#ifndef BOARD_EMULATED
    IWDG_KR = IWDG_KEY_START;      /* starting it first also enables LSI */
    IWDG_KR = IWDG_KEY_UNLOCK;
    IWDG_PR = 3u;                  /* /32: 1 kHz */
    IWDG_RLR = IWDG_RELOAD;
    IWDG_KR = IWDG_KEY_RELOAD;
#endif
}

void hal_init(void)
{
    iwdg_boot = (RCC_CSR & RCC_CSR_IWDGRSTF) != 0u;
    RCC_CSR |= RCC_CSR_RMVF;
    clock_init();
    pins_init();
    RCC_APB2ENR |= RCC_APB2_TIM1;
    RCC_APB1ENR |= RCC_APB1_TIM2 | RCC_APB1_TIM5;
    hal_outputs_config(DRIVE_DIFFERENTIAL);
    encoder_init(TIM2_BASE);
    encoder_init(TIM5_BASE);
    adc_init();
    uart_init();
#ifdef BOARD_PLANT_PORT
    qemu_plant_init();             /* USART2 plant port, TIM2 clock: before the first SysTick */
#endif
    SYST_RVR = SYSCLK_HZ / 1000u - 1u;
    SYST_CVR = 0u;
    SYST_CSR = 7u;                 /* processor clock, interrupt, enable */
    iwdg_init();
}

/* ---- HAL --------------------------------------------------------------------------------- */

size_t hal_uart_read(uint8_t *buf, size_t cap)
{
    size_t n = 0;
    uint16_t tail = rx_tail;
    while (n < cap && tail != rx_head) {
        buf[n++] = rx_buf[tail];
        tail = (uint16_t)((tail + 1u) & (RX_SIZE - 1u));
    }
    rx_tail = tail;
    return n;
}

size_t hal_uart_write(const uint8_t *buf, size_t len)
{
    uint16_t head = tx_head;
    size_t used = (size_t)((head - tx_tail) & (TX_SIZE - 1u));
    if (len > TX_SIZE - 1u - used) {
        return 0; /* whole frames only; the core counts the drop */
    }
    for (size_t i = 0; i < len; i++) {
        tx_buf[head] = buf[i];
        head = (uint16_t)((head + 1u) & (TX_SIZE - 1u));
    }
    tx_head = head;
#ifndef BOARD_EMULATED
    USART_CR1(USART1_BASE) |= USART_CR1_TXEIE;
#else
    /* QEMU's USART raises no TXE interrupt and sends each DR write at once: drain here. */
    while (tx_tail != tx_head) {
        USART_DR(USART1_BASE) = tx_buf[tx_tail];
        tx_tail = (uint16_t)((tx_tail + 1u) & (TX_SIZE - 1u));
    }
#endif
    return len;
}

/* CAN (bxCAN1, PB8/PB9, 500 kbit/s): hal_can_* in stm32f405_can.c. */

void hal_outputs_config(uint8_t drive_type)
{
    out_mode = drive_type;
    TIM_CR1(TIM1_BASE) = 0u;
    TIM_CCR1(TIM1_BASE) = 0u;
    TIM_CCR2(TIM1_BASE) = 0u;
    if (drive_type == DRIVE_ACKERMANN) {
        TIM_PSC(TIM1_BASE) = SERVO_PSC;
        TIM_ARR(TIM1_BASE) = SERVO_ARR;
    } else {
        TIM_PSC(TIM1_BASE) = 0u;
        TIM_ARR(TIM1_BASE) = PWM_ARR;
    }
    TIM_CCMR1(TIM1_BASE) = (6u << 4) | (1u << 3) | (6u << 12) | (1u << 11); /* PWM1, preload */
    TIM_CCER(TIM1_BASE) = (1u << 0) | (1u << 4);
    TIM_BDTR(TIM1_BASE) = TIM_BDTR_MOE;
    TIM_EGR(TIM1_BASE) = TIM_EGR_UG;
    TIM_CR1(TIM1_BASE) = TIM_CR1_ARPE | TIM_CR1_CEN;
}

static uint32_t duty_ccr(int16_t permille)
{
    uint32_t mag = (uint32_t)(permille < 0 ? -(int32_t)permille : permille);
    if (mag > 1000u) {
        mag = 1000u;
    }
    return mag * (PWM_ARR + 1u) / 1000u;
}

void hal_outputs_write(int16_t out_a, int16_t out_b)
{
#ifdef BOARD_PLANT_PORT
    qemu_plant_outputs(out_a, out_b);
#endif
    if (out_mode == DRIVE_ACKERMANN) {
        TIM_CCR1(TIM1_BASE) = out_a > 0 ? (uint32_t)out_a : 0u;
        TIM_CCR2(TIM1_BASE) = out_b > 0 ? (uint32_t)out_b : 0u;
        return;
    }
    GPIO_BSRR(GPIOE_BASE) = out_a < 0 ? (1u << 8) : (1u << (8u + 16u));
    GPIO_BSRR(GPIOE_BASE) = out_b < 0 ? (1u << 10) : (1u << (10u + 16u));
    TIM_CCR1(TIM1_BASE) = duty_ccr(out_a);
    TIM_CCR2(TIM1_BASE) = duty_ccr(out_b);
}

void hal_encoders_read(int32_t *enc_a, int32_t *enc_b)
{
#ifndef BOARD_PLANT_PORT
    *enc_a = (int32_t)TIM_CNT(TIM2_BASE);
    *enc_b = (int32_t)TIM_CNT(TIM5_BASE);
#else
    /* QEMU's timers have no encoder mode (they would count the clock): the counts come from
     * the plant port on USART2. */
    qemu_plant_encoders(enc_a, enc_b);
#endif
}

uint16_t hal_battery_mv(void)
{
#ifdef BOARD_PLANT_PORT
    battery_mv = qemu_plant_battery_mv(); /* QEMU's ADC converts no input: the plant port says */
#else
    /* Result of the conversion started last tick, then start the next one: never blocks. */
    if (ADC_SR(ADC1_BASE) & ADC_SR_EOC) {
        uint32_t raw = ADC_DR(ADC1_BASE) & 0xFFFu;
        battery_mv = (uint16_t)(raw * ADC_VREF_MV * BATTERY_DIVIDER / 4095u);
    }
    ADC_CR2(ADC1_BASE) |= ADC_CR2_SWSTART;
#endif
    return battery_mv;
}

uint32_t hal_millis(void) { return ms_ticks; }

uint64_t hal_micros(void)
{
#ifdef BOARD_PLANT_PORT
    return qemu_clock_us();
#else
    uint32_t ms;
    uint32_t cvr;
    do {
        ms = ms_ticks;
        cvr = SYST_CVR;
    } while (ms != ms_ticks);
    return (uint64_t)ms * 1000u + (SYST_RVR - cvr) / (SYSCLK_HZ / 1000000u);
#endif
}

void hal_iwdg_kick(void)
{
    IWDG_KR = IWDG_KEY_RELOAD;
}

bool hal_reset_was_iwdg(void) { return iwdg_boot; }

void hal_enter_bootloader(void)
{
    hal_outputs_write(0, 0);
    TIM_BDTR(TIM1_BASE) = 0u;
    /* let the UART finish what is queued (bounded: 512 bytes at 115200 baud is ~45 ms) */
    for (uint32_t t0 = ms_ticks; tx_tail != tx_head && ms_ticks - t0 < 60u;) {
    }
    __asm volatile("cpsid i" ::: "memory");
    stm32_request_bootloader();
}

/* ---- main loop --------------------------------------------------------------------------- */

#ifndef CAN_NODE_ID
#define CAN_NODE_ID 1u   /* -DCAN_NODE_ID=n for another node on the bus (1..15) */
#endif
void stm32_can_init(uint32_t bitrate);
void stm32_can_filter(uint8_t node);

int main(void)
{
    hal_init();
#ifndef BOARD_EMULATED
    stm32_can_init(500000u);
    stm32_can_filter(CAN_NODE_ID);
    mc_can_enable(CAN_NODE_ID);
#endif
    mc_init(BOARD_ID, DRIVE_DIFFERENTIAL);
    uint32_t done = ms_ticks;
    for (;;) {
#ifdef BOARD_PLANT_PORT
        qemu_plant_poll();
#endif
        mc_poll();
        if (ms_ticks != done) {
            done++;            /* one tick per SysTick; a late loop catches up tick by tick */
#ifdef BOARD_PLANT_PORT
            qemu_plant_tick(done);
#endif
            mc_tick();
#ifdef BOARD_PLANT_PORT
            qemu_plant_send();
#endif
        } else {
            __asm volatile("wfi");
        }
    }
}
