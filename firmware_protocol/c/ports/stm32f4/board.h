/*
 * board.h - the pieces of the STM32F405/F407 port and how they meet.
 *
 *   startup.c        vector table, reset handler, fault vectors
 *   main.c           the card instance, the HAL table, clocks, the 1 kHz SysTick
 *   uart_transport.c USART1: the serial transport (PROTOCOL.md §9), IRQ driven
 *   can_transport.c  CAN1 (bxCAN): the CAN transport (real boards)
 *   plant_board.c    the real board's plant side: encoder timers, enable GPIOs,
 *                    limit-switch GPIOs, the DAC setpoint
 *   plant_pil.c      the processor-in-the-loop plant side: the same functions as
 *                    exchanges with a plant process by semihosting (QEMU netduinoplus2)
 *
 * A build links startup.c, main.c, one transport and one plant file.
 * Interrupt priorities: USART1, CAN1 RX0/TX/SCE and SysTick all at
 * BOARD_IRQ_PRIORITY, so that hil_card_rx, hil_card_poll and hil_card_fault
 * never preempt one another (hil_card.h).
 */
#ifndef BOARD_H
#define BOARD_H

#include <stdbool.h>
#include <stdint.h>

#include "hil_card.h"

#define BOARD_SYSCLK_HZ 168000000u
#define BOARD_PCLK1_HZ 42000000u  /* APB1 = SYSCLK / 4 */
#define BOARD_PCLK2_HZ 84000000u  /* APB2 = SYSCLK / 2 */
#define BOARD_TICK_HZ 1000u
#define BOARD_IRQ_PRIORITY 0x80u  /* one level for every card interrupt */

#ifndef BOARD_NODE_ID
#define BOARD_NODE_ID 1u
#endif
#ifndef BOARD_DRIVE_MASK
#define BOARD_DRIVE_MASK 0x01u
#endif

/* Why board_fatal was called (sent to the PIL plant, kept in g_fatal_reason). */
#define BOARD_FATAL_HARDFAULT 1u
#define BOARD_FATAL_UNEXPECTED_IRQ 2u
#define BOARD_FATAL_RETURNED 3u
#define BOARD_FATAL_CLOCK 4u
#define BOARD_FATAL_CONFIG 5u

/* --- main.c -------------------------------------------------------------- */
extern hil_card_t g_card;
uint32_t board_now_us(void);
void board_irq_enable(uint32_t irq);
/* A fault the port found inside a HAL call (where hil_card_fault would reenter
 * the card): latched by the next tick. */
void board_defer_fault(uint8_t axis, uint8_t code);
/* Unrecoverable: every drive off at once (no card call), a FaultEvent per
 * drive on the transport if it still works, then halt with interrupts off. */
void board_fatal(uint8_t reason) __attribute__((noreturn));

/* What the handlers cost, in SysTick counts (168 MHz core clock), the
 * longest since boot, without the time spent waiting for the PIL plant
 * (plant_wait_counts). With QEMU's -icount shift=0 one instruction is 1 ns of
 * virtual time, 0.168 counts: docs/porting.md. */
typedef struct board_cost {
    uint32_t rx_frame_max; /* the transport's RX interrupt that completed a frame */
    uint32_t rx_byte_max;  /* ... that did not */
    uint32_t tick_max;     /* the SysTick handler (tick, deferred faults, poll) */
    uint32_t frames;       /* frames measured */
} board_cost_t;
extern board_cost_t g_cost;
uint32_t board_cost_begin(void);
/* Counts since `begin`, minus the plant waits meanwhile (handlers under 1 ms). */
uint32_t board_cost_end(uint32_t begin);
/* SysTick counts the plant side waited (PIL; 0 on the board), cumulative. */
uint32_t plant_wait_counts(void);

/* --- the transport (uart_transport.c or can_transport.c) ----------------- */
void transport_init(void);
bool transport_send(void *ctx, const hil_frame_t *frame);
/* Send a frame by polling, interrupts off (board_fatal only). */
void transport_send_polled(const hil_frame_t *frame);
/* PIL tests: act as if USART1's status register had these bits (ORE), now. */
void transport_inject_status(uint32_t sr_bits);
/* USART1 overruns seen since boot (serial transport only). */
uint32_t transport_overruns(void);

/* --- the plant side (plant_board.c or plant_pil.c) ------------------------ */
void plant_init(void);
uint8_t plant_read_limits(void *ctx);
void plant_latch_encoders(void *ctx, int32_t counts[HIL_AXIS_COUNT]);
void plant_drive_enable(void *ctx, uint8_t axis, bool enable);
void plant_drive_setpoint(void *ctx, uint8_t axis, uint8_t mode, int32_t setpoint_micro);
void plant_event(void *ctx, const hil_event_t *event);
/* Once per tick, before hil_card_poll (the real board: extend 16-bit encoder
 * counts; PIL: advance the plant to now). */
void plant_tick(uint32_t now_us);
/* Every enable line off, now, without the card (board_fatal). */
void plant_all_off(uint8_t reason);
/* A received frame, before the card sees it (PIL: note a Sync's seq for the
 * plant's ground-truth log; the board: nothing). */
void plant_on_rx(const hil_frame_t *frame);

#endif /* BOARD_H */
