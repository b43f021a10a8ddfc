/*
 * main.c - the card on an STM32F405/F407: clocks, the HAL table, the 1 kHz
 * tick, the boot sequence and the fatal-fault path.
 *
 * Time: TIM5 counts microseconds (board_now_us); a 168 MHz SysTick (PM0214
 * §4.5) interrupts every millisecond. The tick runs the plant side's periodic work, latches the faults found
 * inside HAL calls, calls hil_card_poll and reloads the independent watchdog.
 */
#include <stddef.h>

#include "board.h"
#include "stm32f4_regs.h"

#ifndef BOARD_HSE_HZ
#define BOARD_HSE_HZ 8000000u /* Olimex STM32-H405, STM32F4-Discovery; Feather F405: 12 MHz */
#endif
#define SYSTICK_RELOAD (BOARD_SYSCLK_HZ / BOARD_TICK_HZ - 1u)
#ifdef BOARD_PIL
#define BOARD_TIM5_CLK_HZ 1000000000u
#else
#define BOARD_TIM5_CLK_HZ (2u * BOARD_PCLK1_HZ)
#endif
#define BOOT_MAGIC 0xB0075AFEu
#define CLOCK_WAIT_LOOPS 1000000u

void SysTick_Handler(void);

hil_card_t g_card;
board_cost_t g_cost;

static volatile uint8_t g_deferred[HIL_AXIS_COUNT];
static volatile uint8_t g_fatal_reason;

/* Survives a reset (not a power cycle): the boot counter (PROTOCOL.md §6.7). */
static uint32_t boot_magic __attribute__((section(".noinit")));
static uint32_t boot_count __attribute__((section(".noinit")));

uint32_t board_now_us(void)
{
    return TIM_CNT(PERIPH_TIM5);
}

/* TIM5, 32 bits, free running at 1 MHz: the card's clock (it never loses
 * time, whatever a handler's length). On silicon its clock is 2 x PCLK1 =
 * 84 MHz (RM0090 §7.2, timer clocks); QEMU's timer model counts a 1 GHz
 * clock. */
static void clock_us_start(void)
{
    RCC_APB1ENR |= RCC_APB1ENR_TIM5EN;
    TIM_CR1(PERIPH_TIM5) = 0u;
    TIM_PSC(PERIPH_TIM5) = BOARD_TIM5_CLK_HZ / 1000000u - 1u;
    TIM_ARR(PERIPH_TIM5) = 0xFFFFFFFFu;
    TIM_EGR(PERIPH_TIM5) = TIM_EGR_UG; /* load the prescaler */
    TIM_CNT(PERIPH_TIM5) = 0u;
    TIM_CR1(PERIPH_TIM5) = TIM_CR1_CEN;
}

static uint32_t hal_now_us(void *ctx)
{
    (void)ctx;
    return board_now_us();
}

static const hil_hal_t hal = {
    NULL,
    hal_now_us,
    plant_latch_encoders,
    plant_read_limits,
    plant_drive_enable,
    plant_drive_setpoint,
    transport_send,
    plant_event,
};

void board_irq_enable(uint32_t irq)
{
    NVIC_IPR_BYTE(irq) = BOARD_IRQ_PRIORITY;
    NVIC_ISER(irq >> 5) = 1u << (irq & 31u);
}

void board_defer_fault(uint8_t axis, uint8_t code)
{
    if (axis < HIL_AXIS_COUNT && g_deferred[axis] == HIL_FAULT_NONE) {
        g_deferred[axis] = code;
    }
}

/* HSE -> PLL -> 168 MHz SYSCLK, APB1 42 MHz, APB2 84 MHz (RM0090 §6.3.2,
 * §7.3.2: VCO input 2 MHz, PLLN 168, PLLP 2, PLLQ 7 for 48 MHz). Bounded
 * waits: a dead crystal halts the card with its drives off. */
static void clock_init(void)
{
#ifndef BOARD_PIL /* QEMU's netduinoplus2 runs at its fixed clock; its RCC is not modelled */
    uint32_t n;
    RCC_CR |= RCC_CR_HSEON;
    for (n = 0u; !(RCC_CR & RCC_CR_HSERDY); n++) {
        if (n == CLOCK_WAIT_LOOPS) {
            board_fatal(BOARD_FATAL_CLOCK);
        }
    }
    FLASH_ACR = FLASH_ACR_LATENCY_5WS | FLASH_ACR_PRFTEN | FLASH_ACR_ICEN | FLASH_ACR_DCEN;
    RCC_CFGR = RCC_CFGR_PPRE1_DIV4 | RCC_CFGR_PPRE2_DIV2;
    RCC_PLLCFGR = (BOARD_HSE_HZ / 2000000u) | (168u << 6) | (0u << 16) | RCC_PLLCFGR_PLLSRC_HSE |
                  (7u << 24);
    RCC_CR |= RCC_CR_PLLON;
    for (n = 0u; !(RCC_CR & RCC_CR_PLLRDY); n++) {
        if (n == CLOCK_WAIT_LOOPS) {
            board_fatal(BOARD_FATAL_CLOCK);
        }
    }
    RCC_CFGR |= RCC_CFGR_SW_PLL;
    for (n = 0u; (RCC_CFGR & RCC_CFGR_SWS_MASK) != RCC_CFGR_SWS_PLL; n++) {
        if (n == CLOCK_WAIT_LOOPS) {
            board_fatal(BOARD_FATAL_CLOCK);
        }
    }
#endif
}

/* The IWDG resets a hung MCU (which drops every enable line): LSI 32 kHz / 32
 * = 1 kHz, 50 counts = 50 ms without a tick (RM0090 §21.3). */
static void iwdg_start(void)
{
#ifndef BOARD_NO_IWDG
    IWDG_KR = 0xCCCCu;
    IWDG_KR = 0x5555u;
    IWDG_PR = 3u;
    IWDG_RLR = 50u;
    IWDG_KR = 0xAAAAu;
#endif
}

/* The SysTick's value and the plant waits so far. The waits are read at the
 * end: their sum minus the sum at the start, as the SysTick counts down. */
static uint32_t cost_wait0;

uint32_t board_cost_begin(void)
{
    cost_wait0 = plant_wait_counts();
    return SYST_CVR;
}

uint32_t board_cost_end(uint32_t begin)
{
    uint32_t now = SYST_CVR;
    uint32_t elapsed = (begin >= now) ? begin - now : begin + (SYSTICK_RELOAD + 1u - now);
    uint32_t waited = plant_wait_counts() - cost_wait0;
    return elapsed > waited ? elapsed - waited : 0u;
}

void SysTick_Handler(void)
{
    uint8_t axis;
    uint32_t begin = board_cost_begin();
    uint32_t cost;
    plant_tick(board_now_us());
    for (axis = 0u; axis < HIL_AXIS_COUNT; axis++) {
        uint8_t code = g_deferred[axis];
        if (code != HIL_FAULT_NONE) {
            g_deferred[axis] = HIL_FAULT_NONE;
            (void)hil_card_fault(&g_card, axis, code);
        }
    }
    hil_card_poll(&g_card);
    IWDG_KR = 0xAAAAu;
    cost = board_cost_end(begin);
    if (cost > g_cost.tick_max) {
        g_cost.tick_max = cost;
    }
}

void board_fatal(uint8_t reason)
{
    uint8_t axis;
    __asm__ volatile("cpsid i" ::: "memory");
    g_fatal_reason = reason;
    plant_all_off(reason);
    for (axis = 0u; axis < HIL_AXIS_COUNT; axis++) {
        hil_msg_t msg;
        hil_frame_t frame;
        if (!((BOARD_DRIVE_MASK >> axis) & 1u)) {
            continue;
        }
        msg.function = HIL_FN_FAULT_EVENT;
        msg.node_id = BOARD_NODE_ID;
        msg.u.fault_event.axis = axis;
        msg.u.fault_event.fault = HIL_FAULT_DRIVE;
        msg.u.fault_event.card_time_us = board_now_us();
        if (hil_encode(&msg, &frame) == HIL_OK) {
            transport_send_polled(&frame);
        }
    }
    for (;;) {
        /* The IWDG, if running, resets the MCU from here; the drives stay off. */
        __asm__ volatile("wfi");
    }
}

int main(void)
{
    hil_card_config_t cfg;
    clock_init();
    clock_us_start();
    /* The SysTick counts from here (the clock of the plant side's bounded
     * waits); its interrupt, the 1 kHz tick, is enabled once the card is up. */
    SYST_RVR = SYSTICK_RELOAD;
    SYST_CVR = 0u;
    SYST_CSR = SYST_CSR_CLKSOURCE | SYST_CSR_ENABLE;
    plant_init(); /* every enable line off before anything else */
    if (boot_magic != BOOT_MAGIC) {
        boot_magic = BOOT_MAGIC;
        boot_count = 0u;
    }
    boot_count = (boot_count + 1u) & 0xFFu;
    hil_card_default_config(&cfg);
    cfg.node_id = BOARD_NODE_ID;
    cfg.boot_counter = (uint8_t)boot_count;
    cfg.drive_mask = BOARD_DRIVE_MASK;
    if (hil_card_init(&g_card, &hal, &cfg) != HIL_OK) {
        board_fatal(BOARD_FATAL_CONFIG);
    }
    transport_init();
    SCB_SHPR3 = (SCB_SHPR3 & 0x00FFFFFFu) | ((uint32_t)BOARD_IRQ_PRIORITY << 24);
    SYST_CSR = SYST_CSR_CLKSOURCE | SYST_CSR_TICKINT | SYST_CSR_ENABLE;
    iwdg_start();
    hil_card_start(&g_card);
    for (;;) {
        __asm__ volatile("wfi");
    }
}
