/*
 * startup.c - reset handler and vector table of the STM32F405/F407 port.
 *
 * The vector table's layout is RM0090 §12.2 table 61 (16 Cortex-M4 system
 * exceptions, then the 82 peripheral interrupts of the F405/F407); the core
 * takes the initial stack pointer and the reset vector from its first two
 * words (PM0214 §2.3.4). Every vector the port does not use goes to
 * Default_Handler, which treats an unexpected interrupt as a fatal fault:
 * the drives off, then a halt (board_fatal).
 */
#include <stdint.h>

#include "board.h"
#include "stm32f4_regs.h"

extern uint32_t _estack, _sidata, _sdata, _edata, _sbss, _ebss;

void Reset_Handler(void);
void Default_Handler(void);
void HardFault_Handler(void);
void SysTick_Handler(void);
void USART1_IRQHandler(void);
void CAN1_TX_IRQHandler(void);
void CAN1_RX0_IRQHandler(void);
void CAN1_SCE_IRQHandler(void);

int main(void);

typedef void (*vector_t)(void);

/* Weak aliases: a build without the CAN transport leaves its vectors here. */
void CAN1_TX_IRQHandler(void) __attribute__((weak, alias("Default_Handler")));
void CAN1_RX0_IRQHandler(void) __attribute__((weak, alias("Default_Handler")));
void CAN1_SCE_IRQHandler(void) __attribute__((weak, alias("Default_Handler")));
void USART1_IRQHandler(void) __attribute__((weak, alias("Default_Handler")));

#define SYSTEM_VECTORS 16u

__attribute__((section(".isr_vector"), used))
static const vector_t vectors[SYSTEM_VECTORS + IRQ_COUNT] = {
    [0] = (vector_t)(uintptr_t)&_estack,
    [1] = Reset_Handler,
    [2] = Default_Handler,   /* NMI */
    [3] = HardFault_Handler,
    [4] = HardFault_Handler, /* MemManage (not enabled: escalates to HardFault) */
    [5] = HardFault_Handler, /* BusFault */
    [6] = HardFault_Handler, /* UsageFault */
    [11] = Default_Handler,  /* SVCall */
    [12] = Default_Handler,  /* DebugMonitor */
    [14] = Default_Handler,  /* PendSV */
    [15] = SysTick_Handler,
    [SYSTEM_VECTORS + IRQ_CAN1_TX] = CAN1_TX_IRQHandler,
    [SYSTEM_VECTORS + IRQ_CAN1_RX0] = CAN1_RX0_IRQHandler,
    [SYSTEM_VECTORS + IRQ_CAN1_SCE] = CAN1_SCE_IRQHandler,
    [SYSTEM_VECTORS + IRQ_USART1] = USART1_IRQHandler,
};

void Reset_Handler(void)
{
    const uint32_t *src = &_sidata;
    uint32_t *dst = &_sdata;
    while (dst < &_edata) {
        *dst++ = *src++;
    }
    for (dst = &_sbss; dst < &_ebss; dst++) {
        *dst = 0u;
    }
    /* The FPU (CP10, CP11) on, before any code that the compiler may let use it. */
    SCB_CPACR |= 0xFu << 20;
    (void)main();
    board_fatal(BOARD_FATAL_RETURNED);
}

void Default_Handler(void)
{
    board_fatal(BOARD_FATAL_UNEXPECTED_IRQ);
}

void HardFault_Handler(void)
{
    board_fatal(BOARD_FATAL_HARDFAULT);
}
