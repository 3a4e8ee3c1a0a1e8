/* STM32F405 bxCAN1 driver (register level, RM0090 chapter 32): the hal_can_* functions.
 *
 * Pins     PB8 CAN1_RX / PB9 CAN1_TX, AF9, to a 3.3 V transceiver (SN65HVD230 or similar).
 * Timing   APB1 42 MHz; BRP = 42 MHz / (14 x bitrate): 500 kbit/s -> BRP 6 (7 MHz tq clock),
 *          1 sync + BS1 11 + BS2 2 = 14 tq, sample point 85.7 %, SJW 1.
 * Filter   bank 0, 32-bit mask mode, FIFO0: standard id node << 5 with mask 0x7E0, IDE = 0 and
 *          RTR = 0 required: only this node's data frames reach the FIFO.
 * Modes    ABOM (automatic bus-off recovery), TXFP (transmit in request order: multi-frame
 *          messages stay in order), no automatic wake-up, automatic retransmission on.
 * IRQs     FIFO0 pending: copy frames into the RX ring (overruns counted). TX mailbox empty:
 *          refill from the TX ring. SCE: count bus-off entries. The core pops and pushes only.
 * QEMU     (netduinoplus2, BOARD_QEMU) has no bxCAN: stm32_can_init does nothing and every send
 *          is refused. */
#include <stdbool.h>
#include <stdint.h>

#include "../can_map.h"
#include "../hal.h"
#include "stm32f405_regs.h"

void stm32_can_init(uint32_t bitrate);
void CAN1_TX_IRQHandler(void);
void CAN1_RX0_IRQHandler(void);
void CAN1_SCE_IRQHandler(void);

#define CAN1_BASE     0x40006400u
#define CAN_MCR       REG(CAN1_BASE + 0x000u)
#define CAN_MSR       REG(CAN1_BASE + 0x004u)
#define CAN_TSR       REG(CAN1_BASE + 0x008u)
#define CAN_RF0R      REG(CAN1_BASE + 0x00Cu)
#define CAN_IER       REG(CAN1_BASE + 0x014u)
#define CAN_ESR       REG(CAN1_BASE + 0x018u)
#define CAN_BTR       REG(CAN1_BASE + 0x01Cu)
#define CAN_TIR(i)    REG(CAN1_BASE + 0x180u + 0x10u * (i))
#define CAN_TDTR(i)   REG(CAN1_BASE + 0x184u + 0x10u * (i))
#define CAN_TDLR(i)   REG(CAN1_BASE + 0x188u + 0x10u * (i))
#define CAN_TDHR(i)   REG(CAN1_BASE + 0x18Cu + 0x10u * (i))
#define CAN_RI0R      REG(CAN1_BASE + 0x1B0u)
#define CAN_RDT0R     REG(CAN1_BASE + 0x1B4u)
#define CAN_RDL0R     REG(CAN1_BASE + 0x1B8u)
#define CAN_RDH0R     REG(CAN1_BASE + 0x1BCu)
#define CAN_FMR       REG(CAN1_BASE + 0x200u)
#define CAN_FM1R      REG(CAN1_BASE + 0x204u)
#define CAN_FS1R      REG(CAN1_BASE + 0x20Cu)
#define CAN_FFA1R     REG(CAN1_BASE + 0x214u)
#define CAN_FA1R      REG(CAN1_BASE + 0x21Cu)
#define CAN_F0R1      REG(CAN1_BASE + 0x240u)
#define CAN_F0R2      REG(CAN1_BASE + 0x244u)

#define MCR_INRQ  (1u << 0)
#define MCR_SLEEP (1u << 1)
#define MCR_TXFP  (1u << 2)
#define MCR_ABOM  (1u << 6)
#define MSR_INAK  (1u << 0)
#define MSR_ERRI  (1u << 2)
#define TSR_TME0  (1u << 26)
#define TSR_TME_ALL (7u << 26)
#define RF0R_FMP0 (3u << 0)
#define RF0R_FOVR0 (1u << 4)
#define RF0R_RFOM0 (1u << 5)
#define IER_TMEIE  (1u << 0)
#define IER_FMPIE0 (1u << 1)
#define IER_FOVIE0 (1u << 3)
#define IER_BOFIE  (1u << 10)
#define IER_ERRIE  (1u << 15)
#define ESR_BOFF   (1u << 2)
#define TIR_TXRQ   (1u << 0)
#define RIR_RTR    (1u << 1)
#define RIR_IDE    (1u << 2)
#define FMR_FINIT  (1u << 0)

#define RCC_APB1_CAN1 (1u << 25)
#define GPIOB_MODER   REG(0x40020400u + 0x00u)
#define GPIOB_OSPEEDR REG(0x40020400u + 0x08u)
#define GPIOB_PUPDR   REG(0x40020400u + 0x0Cu)
#define GPIOB_AFRH    REG(0x40020400u + 0x24u)
#define IRQ_CAN1_TX   19u
#define IRQ_CAN1_RX0  20u
#define IRQ_CAN1_SCE  22u
#define NVIC_ICER(n)  REG(0xE000E180u + 4u * (n))

#define APB1_HZ      42000000u
#define INIT_WAIT    200000u
#define RXQ          32u   /* powers of two: index masks */
#define TXQ          32u

typedef struct {
    uint32_t id;
    uint32_t lo;
    uint32_t hi;
    uint8_t len;
} ring_frame_t;

static volatile ring_frame_t rxq[RXQ];
static volatile uint32_t rx_head;   /* ISR */
static volatile uint32_t rx_tail;   /* main */
static volatile uint32_t rx_overruns;
static volatile ring_frame_t txq[TXQ];
static volatile uint32_t tx_head;   /* main */
static volatile uint32_t tx_tail;   /* ISR (and main with the TX interrupt masked) */
static volatile uint16_t bus_offs;
static bool can_up;

static void irq_enable(uint32_t irq) { NVIC_ISER(irq / 32u) = 1u << (irq % 32u); }

void stm32_can_init(uint32_t bitrate)
{
#ifdef BOARD_QEMU
    (void)bitrate;
#else
    RCC_AHB1ENR |= RCC_AHB1_GPIOB;
    RCC_APB1ENR |= RCC_APB1_CAN1;
    /* PB8, PB9: alternate function 9, high speed, pull-up on RX */
    GPIOB_MODER = (GPIOB_MODER & ~(0xFu << 16)) | (0xAu << 16);
    GPIOB_OSPEEDR |= 0xFu << 16;
    GPIOB_PUPDR = (GPIOB_PUPDR & ~(0xFu << 16)) | (0x1u << 16);
    GPIOB_AFRH = (GPIOB_AFRH & ~0xFFu) | 0x99u;

    CAN_MCR = MCR_INRQ;                                     /* leave sleep, request init */
    for (uint32_t i = 0; i < INIT_WAIT && !(CAN_MSR & MSR_INAK); i++) {
    }
    CAN_MCR = MCR_INRQ | MCR_ABOM | MCR_TXFP;
    uint32_t btr = can_map_btr(APB1_HZ, bitrate);
    CAN_BTR = btr != 0u ? btr : can_map_btr(APB1_HZ, 500000u);   /* 500 kbit/s: BRP 6 */

    CAN_FMR |= FMR_FINIT;
    CAN_FA1R &= ~1u;
    CAN_FM1R &= ~1u;                                        /* bank 0: mask mode */
    CAN_FS1R |= 1u;                                         /* 32-bit scale */
    CAN_FFA1R &= ~1u;                                       /* -> FIFO0 */
    CAN_F0R1 = CAN_ID(0, 0) << 21;                          /* set by stm32_can_filter */
    CAN_F0R2 = (CAN_NODE_MASK_ID << 21) | RIR_IDE | RIR_RTR;
    CAN_FA1R |= 1u;
    CAN_FMR &= ~FMR_FINIT;

    CAN_IER = IER_FMPIE0 | IER_FOVIE0 | IER_TMEIE | IER_BOFIE | IER_ERRIE;
    irq_enable(IRQ_CAN1_TX);
    irq_enable(IRQ_CAN1_RX0);
    irq_enable(IRQ_CAN1_SCE);
    CAN_MCR &= ~MCR_INRQ;                                   /* joins after 11 recessive bits */
    for (uint32_t i = 0; i < INIT_WAIT && (CAN_MSR & MSR_INAK); i++) {
    }
    can_up = true;
#endif
}

/* The acceptance filter for our node id (bank 0, set after init). */
void stm32_can_filter(uint8_t node);
void stm32_can_filter(uint8_t node)
{
#ifndef BOARD_QEMU
    CAN_FMR |= FMR_FINIT;
    CAN_FA1R &= ~1u;
    CAN_F0R1 = CAN_ID(node, 0) << 21;
    CAN_FA1R |= 1u;
    CAN_FMR &= ~FMR_FINIT;
#else
    (void)node;
#endif
}

/* Move queued frames into free mailboxes. Caller: the TX ISR, or main with the TX IRQ masked. */
static void tx_refill(void)
{
    while (tx_tail != tx_head) {
        uint32_t tsr = CAN_TSR;
        if (!(tsr & TSR_TME_ALL)) {
            return;
        }
        uint32_t mb = (tsr >> 24) & 3u;                     /* CODE: the next free mailbox */
        const volatile ring_frame_t *f = &txq[tx_tail & (TXQ - 1u)];
        CAN_TDTR(mb) = f->len;
        CAN_TDLR(mb) = f->lo;
        CAN_TDHR(mb) = f->hi;
        CAN_TIR(mb) = (f->id << 21) | TIR_TXRQ;
        tx_tail++;
    }
}

void CAN1_TX_IRQHandler(void)
{
    CAN_TSR = (1u << 0) | (1u << 8) | (1u << 16);           /* RQCP0..2: acknowledge */
    tx_refill();
}

void CAN1_RX0_IRQHandler(void)
{
    while (CAN_RF0R & RF0R_FMP0) {
        uint32_t rir = CAN_RI0R;
        if (rx_head - rx_tail < RXQ) {
            volatile ring_frame_t *f = &rxq[rx_head & (RXQ - 1u)];
            f->id = (rir & RIR_IDE) ? ((rir >> 3) | CAN_ID_EXT_FLAG) : (rir >> 21);
            if (rir & RIR_RTR) {
                f->id |= CAN_ID_RTR_FLAG;
            }
            uint32_t dlc = CAN_RDT0R & 0xFu;
            f->len = (uint8_t)(dlc > 8u ? 8u : dlc);
            f->lo = CAN_RDL0R;
            f->hi = CAN_RDH0R;
            rx_head++;
        } else {
            rx_overruns++;
        }
        CAN_RF0R = RF0R_RFOM0;                              /* release the FIFO slot */
    }
    if (CAN_RF0R & RF0R_FOVR0) {
        rx_overruns++;
        CAN_RF0R = RF0R_FOVR0;
    }
}

void CAN1_SCE_IRQHandler(void)
{
    /* only BOFIE is enabled among the error sources: each interrupt is one bus-off entry (ABOM
     * leaves it by itself after 128 x 11 recessive bits) */
    if (CAN_ESR & ESR_BOFF) {
        bus_offs++;
    }
    CAN_MSR = MSR_ERRI;
}

bool hal_can_send(uint32_t id, const uint8_t *data, uint8_t len)
{
    if (!can_up || len > 8u || id > 0x7FFu || tx_head - tx_tail >= TXQ) {
        return false;
    }
    uint8_t b[8] = {0};
    for (uint8_t i = 0; i < len; i++) {
        b[i] = data[i];
    }
    volatile ring_frame_t *f = &txq[tx_head & (TXQ - 1u)];
    f->id = id;
    f->len = len;
    f->lo = (uint32_t)b[0] | ((uint32_t)b[1] << 8) | ((uint32_t)b[2] << 16) | ((uint32_t)b[3] << 24);
    f->hi = (uint32_t)b[4] | ((uint32_t)b[5] << 8) | ((uint32_t)b[6] << 16) | ((uint32_t)b[7] << 24);
    tx_head++;
    NVIC_ICER(IRQ_CAN1_TX / 32u) = 1u << (IRQ_CAN1_TX % 32u);  /* the ISR refills too */
    tx_refill();
    irq_enable(IRQ_CAN1_TX);
    return true;
}

bool hal_can_recv(uint32_t *id, uint8_t *data, uint8_t *len)
{
    if (rx_tail == rx_head) {
        return false;
    }
    const volatile ring_frame_t *f = &rxq[rx_tail & (RXQ - 1u)];
    *id = f->id;
    *len = f->len;
    for (uint8_t i = 0; i < f->len; i++) {
        data[i] = (uint8_t)((i < 4u ? f->lo >> (8u * i) : f->hi >> (8u * (i - 4u))) & 0xFFu);
    }
    rx_tail++;
    return true;
}

bool hal_can_bus_off(void)
{
    return can_up && (CAN_ESR & ESR_BOFF) != 0u;
}

void hal_can_counters(uint8_t *tec, uint8_t *rec, uint16_t *offs)
{
    uint32_t esr = can_up ? CAN_ESR : 0u;
    *tec = (uint8_t)(esr >> 16);
    *rec = (uint8_t)(esr >> 24);
    *offs = bus_offs;
}

/* Frames the RX ring or FIFO0 had no room for (for a debugger; not on the wire). */
uint32_t stm32_can_rx_overruns(void);
uint32_t stm32_can_rx_overruns(void) { return rx_overruns; }
