/* STM32F405 register map: only the registers this board uses, from RM0090 (no vendor headers).
 * REG(addr) is a volatile 32-bit register at an absolute address. */
#ifndef AINS_STM32F405_REGS_H
#define AINS_STM32F405_REGS_H

#include <stdint.h>

#define REG(addr) (*(volatile uint32_t *)(uintptr_t)(addr))

/* RCC (0x40023800) */
#define RCC_BASE        0x40023800u
#define RCC_CR          REG(RCC_BASE + 0x00u)
#define RCC_PLLCFGR     REG(RCC_BASE + 0x04u)
#define RCC_CFGR        REG(RCC_BASE + 0x08u)
#define RCC_CIR         REG(RCC_BASE + 0x0Cu)
#define RCC_AHB1ENR     REG(RCC_BASE + 0x30u)
#define RCC_APB1ENR     REG(RCC_BASE + 0x40u)
#define RCC_APB2ENR     REG(RCC_BASE + 0x44u)
#define RCC_CSR         REG(RCC_BASE + 0x74u)
#define RCC_CR_HSEON    (1u << 16)
#define RCC_CR_HSERDY   (1u << 17)
#define RCC_CR_PLLON    (1u << 24)
#define RCC_CR_PLLRDY   (1u << 25)
#define RCC_CFGR_SW_PLL 0x2u
#define RCC_CFGR_SWS_MASK (0x3u << 2)
#define RCC_CFGR_SWS_PLL  (0x2u << 2)
#define RCC_CSR_RMVF    (1u << 24)
#define RCC_CSR_IWDGRSTF (1u << 29)
#define RCC_AHB1_GPIOA  (1u << 0)
#define RCC_AHB1_GPIOB  (1u << 1)
#define RCC_AHB1_GPIOC  (1u << 2)
#define RCC_AHB1_GPIOE  (1u << 4)
#define RCC_APB1_TIM2   (1u << 0)
#define RCC_APB1_TIM5   (1u << 3)
#define RCC_APB1_PWR    (1u << 28)
#define RCC_APB2_TIM1   (1u << 0)
#define RCC_APB2_USART1 (1u << 4)
#define RCC_APB2_ADC1   (1u << 8)
#define RCC_APB2_SYSCFG (1u << 14)

/* FLASH interface, PWR, SYSCFG */
#define FLASH_ACR       REG(0x40023C00u)
#define FLASH_ACR_PRFTEN (1u << 8)
#define FLASH_ACR_ICEN  (1u << 9)
#define FLASH_ACR_DCEN  (1u << 10)
#define PWR_CR          REG(0x40007000u)
#define PWR_CR_VOS      (1u << 14)
#define SYSCFG_MEMRMP   REG(0x40013800u)

/* GPIO ports */
#define GPIOA_BASE      0x40020000u
#define GPIOB_BASE      0x40020400u
#define GPIOC_BASE      0x40020800u
#define GPIOE_BASE      0x40021000u
#define GPIO_MODER(p)   REG((p) + 0x00u)
#define GPIO_OSPEEDR(p) REG((p) + 0x08u)
#define GPIO_PUPDR(p)   REG((p) + 0x0Cu)
#define GPIO_BSRR(p)    REG((p) + 0x18u)
#define GPIO_AFRL(p)    REG((p) + 0x20u)
#define GPIO_AFRH(p)    REG((p) + 0x24u)
#define GPIO_MODE_OUT   1u
#define GPIO_MODE_AF    2u
#define GPIO_MODE_AN    3u

/* USART1 (APB2) */
#define USART1_BASE     0x40011000u
#define USART_SR(u)     REG((u) + 0x00u)
#define USART_DR(u)     REG((u) + 0x04u)
#define USART_BRR(u)    REG((u) + 0x08u)
#define USART_CR1(u)    REG((u) + 0x0Cu)
#define USART_CR2(u)    REG((u) + 0x10u)
#define USART_CR3(u)    REG((u) + 0x14u)
#define USART_SR_ORE    (1u << 3)
#define USART_SR_RXNE   (1u << 5)
#define USART_SR_TXE    (1u << 7)
#define USART_CR1_RE    (1u << 2)
#define USART_CR1_TE    (1u << 3)
#define USART_CR1_RXNEIE (1u << 5)
#define USART_CR1_TXEIE (1u << 7)
#define USART_CR1_UE    (1u << 13)

/* General-purpose and advanced timers */
#define TIM1_BASE       0x40010000u
#define TIM2_BASE       0x40000000u
#define TIM5_BASE       0x40000C00u
#define TIM_CR1(t)      REG((t) + 0x00u)
#define TIM_SMCR(t)     REG((t) + 0x08u)
#define TIM_EGR(t)      REG((t) + 0x14u)
#define TIM_CCMR1(t)    REG((t) + 0x18u)
#define TIM_CCER(t)     REG((t) + 0x20u)
#define TIM_CNT(t)      REG((t) + 0x24u)
#define TIM_PSC(t)      REG((t) + 0x28u)
#define TIM_ARR(t)      REG((t) + 0x2Cu)
#define TIM_CCR1(t)     REG((t) + 0x34u)
#define TIM_CCR2(t)     REG((t) + 0x38u)
#define TIM_BDTR(t)     REG((t) + 0x44u)
#define TIM_CR1_CEN     (1u << 0)
#define TIM_CR1_ARPE    (1u << 7)
#define TIM_EGR_UG      (1u << 0)
#define TIM_BDTR_MOE    (1u << 15)

/* IWDG */
#define IWDG_KR         REG(0x40003000u)
#define IWDG_PR         REG(0x40003004u)
#define IWDG_RLR        REG(0x40003008u)
#define IWDG_KEY_RELOAD 0xAAAAu
#define IWDG_KEY_UNLOCK 0x5555u
#define IWDG_KEY_START  0xCCCCu

/* ADC1 + common */
#define ADC1_BASE       0x40012000u
#define ADC_SR(a)       REG((a) + 0x00u)
#define ADC_CR1(a)      REG((a) + 0x04u)
#define ADC_CR2(a)      REG((a) + 0x08u)
#define ADC_SMPR1(a)    REG((a) + 0x0Cu)
#define ADC_SQR1(a)     REG((a) + 0x2Cu)
#define ADC_SQR3(a)     REG((a) + 0x34u)
#define ADC_DR(a)       REG((a) + 0x4Cu)
#define ADC_CCR         REG(0x40012304u)
#define ADC_SR_EOC      (1u << 1)
#define ADC_CR2_ADON    (1u << 0)
#define ADC_CR2_SWSTART (1u << 30)

/* Cortex-M4 core */
#define SYST_CSR        REG(0xE000E010u)
#define SYST_RVR        REG(0xE000E014u)
#define SYST_CVR        REG(0xE000E018u)
#define NVIC_ISER(n)    REG(0xE000E100u + 4u * (n))
#define SCB_VTOR        REG(0xE000ED08u)
#define SCB_AIRCR       REG(0xE000ED0Cu)
#define SCB_CPACR       REG(0xE000ED88u)
#define SCB_AIRCR_RESET 0x05FA0004u   /* VECTKEY | SYSRESETREQ */

#define IRQ_USART1      37u
#define IRQ_USART2      38u

#define SYSTEM_MEMORY   0x1FFF0000u   /* ROM bootloader (AN2606) */

#endif
