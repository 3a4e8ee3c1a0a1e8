/* STM32F405 startup: vector table, reset handler (.data copy, .bss zero, FPU on), the ROM
 * bootloader jump on a software-reset request, and a fault handler that switches the outputs off. */
#include <stdint.h>

#include "stm32f405_regs.h"

extern uint32_t _sidata;
extern uint32_t _sdata;
extern uint32_t _edata;
extern uint32_t _sbss;
extern uint32_t _ebss;
extern uint32_t _estack;

int main(void);
void Reset_Handler(void);
void Default_Handler(void);
void stm32_request_bootloader(void);

#define BOOT_REQUEST_MAGIC 0xB007B007u

/* Not zeroed at reset: set just before a software reset to ask for the ROM bootloader. */
__attribute__((section(".noinit"))) static volatile uint32_t boot_request;

void NMI_Handler(void) __attribute__((weak, alias("Default_Handler")));
void HardFault_Handler(void) __attribute__((weak, alias("Default_Handler")));
void MemManage_Handler(void) __attribute__((weak, alias("Default_Handler")));
void BusFault_Handler(void) __attribute__((weak, alias("Default_Handler")));
void UsageFault_Handler(void) __attribute__((weak, alias("Default_Handler")));
void SVC_Handler(void) __attribute__((weak, alias("Default_Handler")));
void DebugMon_Handler(void) __attribute__((weak, alias("Default_Handler")));
void PendSV_Handler(void) __attribute__((weak, alias("Default_Handler")));
void SysTick_Handler(void) __attribute__((weak, alias("Default_Handler")));
void USART1_IRQHandler(void) __attribute__((weak, alias("Default_Handler")));
void USART2_IRQHandler(void) __attribute__((weak, alias("Default_Handler"))); /* QEMU plant port */
void CAN1_TX_IRQHandler(void) __attribute__((weak, alias("Default_Handler")));  /* stm32f405_can.c */
void CAN1_RX0_IRQHandler(void) __attribute__((weak, alias("Default_Handler")));
void CAN1_SCE_IRQHandler(void) __attribute__((weak, alias("Default_Handler")));

typedef void (*vector_t)(void);

#define N_IRQ 82u
__attribute__((section(".isr_vector"), used)) static const vector_t vectors[16u + N_IRQ] = {
    [0] = (vector_t)(uintptr_t)&_estack,
    [1] = Reset_Handler,
    [2] = NMI_Handler,
    [3] = HardFault_Handler,
    [4] = MemManage_Handler,
    [5] = BusFault_Handler,
    [6] = UsageFault_Handler,
    [11] = SVC_Handler,
    [12] = DebugMon_Handler,
    [14] = PendSV_Handler,
    [15] = SysTick_Handler,
    [16u + IRQ_USART1] = USART1_IRQHandler,
    [16u + IRQ_USART2] = USART2_IRQHandler,
    [16u + 19u] = CAN1_TX_IRQHandler,
    [16u + 20u] = CAN1_RX0_IRQHandler,
    [16u + 22u] = CAN1_SCE_IRQHandler,
};

/* A bug got us here: outputs off (TIM1 main output disable), then wait for the IWDG to reset the
 * chip, which then boots with IWDG_RESET latched. Unused interrupt slots are 0 = never enabled. */
void Default_Handler(void)
{
    TIM_BDTR(TIM1_BASE) = 0u;
    TIM_CCR1(TIM1_BASE) = 0u;
    TIM_CCR2(TIM1_BASE) = 0u;
    for (;;) {
    }
}

static void jump_to_rom_bootloader(void)
{
    /* Straight after reset: HSI clock, no peripheral enabled, IWDG not started. */
    RCC_APB2ENR |= RCC_APB2_SYSCFG;
    SYSCFG_MEMRMP = 1u; /* system flash mapped at 0 */
    uint32_t sp = REG(SYSTEM_MEMORY);
    uint32_t pc = REG(SYSTEM_MEMORY + 4u);
    __asm volatile("msr msp, %0\n\tbx %1" : : "r"(sp), "r"(pc) : "memory");
}

void stm32_request_bootloader(void)
{
    boot_request = BOOT_REQUEST_MAGIC;
    __asm volatile("dsb" ::: "memory");
    SCB_AIRCR = SCB_AIRCR_RESET;
    for (;;) {
    }
}

void Reset_Handler(void)
{
    if (boot_request == BOOT_REQUEST_MAGIC) {
        boot_request = 0u;
        jump_to_rom_bootloader();
    }
    SCB_CPACR |= 0xFu << 20; /* CP10/CP11 full access: the FPU */
    __asm volatile("dsb\n\tisb" ::: "memory");
    uint32_t *src = &_sidata;
    for (uint32_t *dst = &_sdata; dst < &_edata;) {
        *dst++ = *src++;
    }
    for (uint32_t *dst = &_sbss; dst < &_ebss;) {
        *dst++ = 0u;
    }
    SCB_VTOR = (uint32_t)(uintptr_t)vectors;
    (void)main();
    for (;;) {
    }
}
