/*
 * stm32f4_regs.h - the STM32F405/F407 registers this port uses, by hand.
 *
 * No vendor package (CMSIS, HAL, LL): only the registers the port touches,
 * written from the reference manual RM0090 (rev 19) and, for the Cortex-M4
 * core peripherals (SysTick, NVIC, SCB), the programming manual PM0214. Each
 * block cites the section that defines its layout; bit names are RM0090's.
 */
#ifndef STM32F4_REGS_H
#define STM32F4_REGS_H

#include <stdint.h>

#define REG32(addr) (*(volatile uint32_t *)(uintptr_t)(addr))

/* --- memory map: RM0090 §2.3 table 1 ------------------------------------ */
#define PERIPH_TIM2 0x40000000u
#define PERIPH_TIM3 0x40000400u
#define PERIPH_TIM4 0x40000800u
#define PERIPH_TIM5 0x40000C00u
#define PERIPH_IWDG 0x40003000u
#define PERIPH_CAN1 0x40006400u
#define PERIPH_DAC 0x40007400u
#define PERIPH_TIM8 0x40010400u
#define PERIPH_USART1 0x40011000u
#define PERIPH_GPIOA 0x40020000u
#define PERIPH_GPIOB 0x40020400u
#define PERIPH_GPIOC 0x40020800u
#define PERIPH_RCC 0x40023800u
#define PERIPH_FLASH 0x40023C00u

/* --- RCC: RM0090 §7.3 (register map §7.3.24) ----------------------------- */
#define RCC_CR REG32(PERIPH_RCC + 0x00u)       /* §7.3.1 */
#define RCC_CR_HSEON (1u << 16)
#define RCC_CR_HSERDY (1u << 17)
#define RCC_CR_PLLON (1u << 24)
#define RCC_CR_PLLRDY (1u << 25)
#define RCC_PLLCFGR REG32(PERIPH_RCC + 0x04u)  /* §7.3.2: PLLM[5:0] PLLN[14:6] PLLP[17:16] PLLSRC[22] PLLQ[27:24] */
#define RCC_PLLCFGR_PLLSRC_HSE (1u << 22)
#define RCC_CFGR REG32(PERIPH_RCC + 0x08u)     /* §7.3.3: SW[1:0] SWS[3:2] HPRE[7:4] PPRE1[12:10] PPRE2[15:13] */
#define RCC_CFGR_SW_PLL 2u
#define RCC_CFGR_SWS_MASK (3u << 2)
#define RCC_CFGR_SWS_PLL (2u << 2)
#define RCC_CFGR_PPRE1_DIV4 (5u << 10)
#define RCC_CFGR_PPRE2_DIV2 (4u << 13)
#define RCC_AHB1ENR REG32(PERIPH_RCC + 0x30u)  /* §7.3.10 */
#define RCC_AHB1ENR_GPIOAEN (1u << 0)
#define RCC_AHB1ENR_GPIOBEN (1u << 1)
#define RCC_AHB1ENR_GPIOCEN (1u << 2)
#define RCC_APB1ENR REG32(PERIPH_RCC + 0x40u)  /* §7.3.13 */
#define RCC_APB1ENR_TIM2EN (1u << 0)
#define RCC_APB1ENR_TIM3EN (1u << 1)
#define RCC_APB1ENR_TIM4EN (1u << 2)
#define RCC_APB1ENR_TIM5EN (1u << 3)
#define RCC_APB1ENR_CAN1EN (1u << 25)
#define RCC_APB1ENR_DACEN (1u << 29)
#define RCC_APB2ENR REG32(PERIPH_RCC + 0x44u)  /* §7.3.14 */
#define RCC_APB2ENR_TIM8EN (1u << 1)
#define RCC_APB2ENR_USART1EN (1u << 4)

/* --- FLASH interface: RM0090 §3.9.1 (FLASH_ACR) --------------------------- */
#define FLASH_ACR REG32(PERIPH_FLASH + 0x00u)
#define FLASH_ACR_LATENCY_5WS 5u /* 168 MHz at 2.7-3.6 V: §3.5.1 table 10 */
#define FLASH_ACR_PRFTEN (1u << 8)
#define FLASH_ACR_ICEN (1u << 9)
#define FLASH_ACR_DCEN (1u << 10)

/* --- GPIO: RM0090 §8.4 (register map §8.4.11) ----------------------------- */
#define GPIO_MODER(port) REG32((port) + 0x00u)   /* §8.4.1: 2 bits/pin, 00 in, 01 out, 10 AF */
#define GPIO_OTYPER(port) REG32((port) + 0x04u)  /* §8.4.2 */
#define GPIO_OSPEEDR(port) REG32((port) + 0x08u) /* §8.4.3 */
#define GPIO_PUPDR(port) REG32((port) + 0x0Cu)   /* §8.4.4: 01 pull-up, 10 pull-down */
#define GPIO_IDR(port) REG32((port) + 0x10u)     /* §8.4.5 */
#define GPIO_ODR(port) REG32((port) + 0x14u)     /* §8.4.6 */
#define GPIO_BSRR(port) REG32((port) + 0x18u)    /* §8.4.7: set [15:0], reset [31:16], atomic */
#define GPIO_AFRL(port) REG32((port) + 0x20u)    /* §8.4.9: 4 bits/pin, pins 0..7 */
#define GPIO_AFRH(port) REG32((port) + 0x24u)    /* §8.4.10: pins 8..15 */
#define GPIO_MODE_IN 0u
#define GPIO_MODE_OUT 1u
#define GPIO_MODE_AF 2u
#define GPIO_MODE_ANALOG 3u
#define GPIO_PULL_UP 1u
#define GPIO_PULL_DOWN 2u
/* Alternate functions: STM32F405xx datasheet (DS8626) table 9. */
#define AF_TIM1_2 1u
#define AF_TIM3_5 2u
#define AF_TIM8_11 3u
#define AF_USART1_3 7u
#define AF_CAN1_2 9u

/* --- USART: RM0090 §30.6 (register map §30.6.8) --------------------------- */
#define USART_SR(u) REG32((u) + 0x00u)  /* §30.6.1 */
#define USART_SR_PE (1u << 0)
#define USART_SR_FE (1u << 1)
#define USART_SR_NF (1u << 2)
#define USART_SR_ORE (1u << 3)
#define USART_SR_RXNE (1u << 5)
#define USART_SR_TC (1u << 6)
#define USART_SR_TXE (1u << 7)
#define USART_DR(u) REG32((u) + 0x04u)  /* §30.6.2 */
#define USART_BRR(u) REG32((u) + 0x08u) /* §30.6.3: USARTDIV = f_pclk / baud (OVER8 = 0) */
#define USART_CR1(u) REG32((u) + 0x0Cu) /* §30.6.4 */
#define USART_CR1_RE (1u << 2)
#define USART_CR1_TE (1u << 3)
#define USART_CR1_RXNEIE (1u << 5)
#define USART_CR1_TXEIE (1u << 7)
#define USART_CR1_UE (1u << 13)
#define USART_CR2(u) REG32((u) + 0x10u) /* §30.6.5 */
#define USART_CR3(u) REG32((u) + 0x14u) /* §30.6.6 */
#define USART_CR3_EIE (1u << 0)

/* --- general-purpose timers TIM2..TIM5: RM0090 §18.4 (map §18.4.21);
 *     advanced TIM8: §17.4 (map §17.4.21), same offsets for what is used --- */
#define TIM_CR1(t) REG32((t) + 0x00u)   /* §18.4.1 */
#define TIM_CR1_CEN (1u << 0)
#define TIM_SMCR(t) REG32((t) + 0x08u)  /* §18.4.3: SMS[2:0] = 011 encoder mode 3 (x4) */
#define TIM_SMCR_SMS_ENCODER3 3u
#define TIM_EGR(t) REG32((t) + 0x14u)   /* §18.4.6 */
#define TIM_EGR_UG (1u << 0)
#define TIM_CCMR1(t) REG32((t) + 0x18u) /* §18.4.7: CC1S[1:0] IC1F[7:4] CC2S[9:8] IC2F[15:12] */
#define TIM_CCER(t) REG32((t) + 0x20u)  /* §18.4.9 */
#define TIM_CNT(t) REG32((t) + 0x24u)   /* §18.4.10 */
#define TIM_PSC(t) REG32((t) + 0x28u)   /* §18.4.11 */
#define TIM_ARR(t) REG32((t) + 0x2Cu)   /* §18.4.12 */

/* --- DAC: RM0090 §14.5 (map §14.5.15) ------------------------------------- */
#define DAC_CR REG32(PERIPH_DAC + 0x00u)      /* §14.5.1 */
#define DAC_CR_EN1 (1u << 0)
#define DAC_DHR12R1 REG32(PERIPH_DAC + 0x08u) /* §14.5.3 */

/* --- IWDG: RM0090 §21.4 (map §21.4.5) ------------------------------------- */
#define IWDG_KR REG32(PERIPH_IWDG + 0x00u)  /* §21.4.1: 0xCCCC start, 0xAAAA reload, 0x5555 unlock */
#define IWDG_PR REG32(PERIPH_IWDG + 0x04u)  /* §21.4.2: LSI / (4 << PR) */
#define IWDG_RLR REG32(PERIPH_IWDG + 0x08u) /* §21.4.3: 12 bits */

/* --- bxCAN: RM0090 §32.9 (register map §32.9.5) --------------------------- */
#define CAN_MCR REG32(PERIPH_CAN1 + 0x000u) /* §32.9.2 */
#define CAN_MCR_INRQ (1u << 0)
#define CAN_MCR_SLEEP (1u << 1)
#define CAN_MCR_TXFP (1u << 2)
#define CAN_MCR_ABOM (1u << 6)
#define CAN_MSR REG32(PERIPH_CAN1 + 0x004u) /* §32.9.2 */
#define CAN_MSR_INAK (1u << 0)
#define CAN_MSR_SLAK (1u << 1)
#define CAN_TSR REG32(PERIPH_CAN1 + 0x008u) /* §32.9.2 */
#define CAN_TSR_TME0 (1u << 26)
#define CAN_TSR_CODE_SHIFT 24u
#define CAN_TSR_TME_ANY (7u << 26)
#define CAN_RF0R REG32(PERIPH_CAN1 + 0x00Cu) /* §32.9.2 */
#define CAN_RF0R_FMP0_MASK 3u
#define CAN_RF0R_FOVR0 (1u << 4)
#define CAN_RF0R_RFOM0 (1u << 5)
#define CAN_IER REG32(PERIPH_CAN1 + 0x014u) /* §32.9.2 */
#define CAN_IER_TMEIE (1u << 0)
#define CAN_IER_FMPIE0 (1u << 1)
#define CAN_IER_FOVIE0 (1u << 3)
#define CAN_IER_BOFIE (1u << 10)
#define CAN_IER_ERRIE (1u << 15)
#define CAN_ESR REG32(PERIPH_CAN1 + 0x018u) /* §32.9.2 */
#define CAN_ESR_BOFF (1u << 2)
#define CAN_BTR REG32(PERIPH_CAN1 + 0x01Cu) /* §32.9.2: BRP[9:0] TS1[19:16] TS2[22:20] SJW[25:24] */
/* TX mailbox n (§32.9.3): TIxR, TDTxR, TDLxR, TDHxR at 0x180 + 0x10 n */
#define CAN_TIR(n) REG32(PERIPH_CAN1 + 0x180u + 0x10u * (n))
#define CAN_TIR_TXRQ (1u << 0)
#define CAN_TDTR(n) REG32(PERIPH_CAN1 + 0x184u + 0x10u * (n))
#define CAN_TDLR(n) REG32(PERIPH_CAN1 + 0x188u + 0x10u * (n))
#define CAN_TDHR(n) REG32(PERIPH_CAN1 + 0x18Cu + 0x10u * (n))
/* RX FIFO 0 mailbox (§32.9.3) */
#define CAN_RI0R REG32(PERIPH_CAN1 + 0x1B0u)
#define CAN_RIR_IDE (1u << 2)
#define CAN_RIR_RTR (1u << 1)
#define CAN_RDT0R REG32(PERIPH_CAN1 + 0x1B4u)
#define CAN_RDL0R REG32(PERIPH_CAN1 + 0x1B8u)
#define CAN_RDH0R REG32(PERIPH_CAN1 + 0x1BCu)
/* Filters (§32.9.4) */
#define CAN_FMR REG32(PERIPH_CAN1 + 0x200u)
#define CAN_FMR_FINIT (1u << 0)
#define CAN_FM1R REG32(PERIPH_CAN1 + 0x204u)  /* 0: mask mode */
#define CAN_FS1R REG32(PERIPH_CAN1 + 0x20Cu)  /* 1: single 32-bit scale */
#define CAN_FFA1R REG32(PERIPH_CAN1 + 0x214u) /* 0: FIFO 0 */
#define CAN_FA1R REG32(PERIPH_CAN1 + 0x21Cu)  /* 1: active */
#define CAN_FR1(bank) REG32(PERIPH_CAN1 + 0x240u + 8u * (bank))
#define CAN_FR2(bank) REG32(PERIPH_CAN1 + 0x244u + 8u * (bank))

/* --- Cortex-M4 core: PM0214 ----------------------------------------------- */
#define SYST_CSR REG32(0xE000E010u) /* PM0214 §4.5.1 */
#define SYST_CSR_ENABLE (1u << 0)
#define SYST_CSR_TICKINT (1u << 1)
#define SYST_CSR_CLKSOURCE (1u << 2)
#define SYST_CSR_COUNTFLAG (1u << 16)
#define SYST_RVR REG32(0xE000E014u) /* PM0214 §4.5.2 */
#define SYST_CVR REG32(0xE000E018u) /* PM0214 §4.5.3 */
#define NVIC_ISER(n) REG32(0xE000E100u + 4u * (n))   /* PM0214 §4.3.2 */
#define NVIC_ICER(n) REG32(0xE000E180u + 4u * (n))   /* PM0214 §4.3.3 */
#define NVIC_IPR_BYTE(irq) (*(volatile uint8_t *)(uintptr_t)(0xE000E400u + (irq))) /* §4.3.7 */
#define SCB_VTOR REG32(0xE000ED08u)  /* PM0214 §4.4.4 */
#define SCB_AIRCR REG32(0xE000ED0Cu) /* PM0214 §4.4.5 */
#define SCB_SHPR3 REG32(0xE000ED20u) /* PM0214 §4.4.8: SysTick priority in [31:24] */
#define SCB_SHCSR REG32(0xE000ED24u) /* PM0214 §4.4.9 */
#define SCB_CFSR REG32(0xE000ED28u)  /* PM0214 §4.4.11 */
#define SCB_CPACR REG32(0xE000ED88u) /* PM0214 §4.6.1: CP10/CP11 full access for the FPU */

/* Interrupt numbers: RM0090 §12.2 table 61 (vector table) */
#define IRQ_CAN1_TX 19u
#define IRQ_CAN1_RX0 20u
#define IRQ_CAN1_SCE 22u
#define IRQ_USART1 37u
#define IRQ_COUNT 82u

#endif /* STM32F4_REGS_H */
