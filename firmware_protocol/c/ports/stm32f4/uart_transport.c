/*
 * uart_transport.c - USART1 as the card's serial transport (PROTOCOL.md §9):
 * COBS + CRC-16 frames through hil_deframer_t, interrupt driven.
 *
 * Pins (DS8626 table 9): PA9 = USART1_TX, PA10 = USART1_RX, AF7; 8N1 at
 * BOARD_UART_BAUD (default 1 Mbit/s, the host's default: BRR = 84 MHz / 1 M =
 * 84 exactly, RM0090 §30.3.4).
 *
 * Receive: the RXNE interrupt pushes each byte into the deframer and gives a
 * completed frame to hil_card_rx. An overrun (ORE: a byte lost because the
 * handler ran late) latches HIL_FAULT_BUS, which disables every drive, and
 * resynchronises the deframer; noise and framing errors are only counted
 * (the CRC drops the frame).
 * Transmit: hal.send encodes into a ring and returns; the TXE interrupt drains
 * it. send also writes what TXE accepts at once (on silicon one byte; QEMU's
 * model transmits at once and has TXE set again, so it drains the lot).
 */
#include "board.h"
#include "stm32f4_regs.h"

#ifndef BOARD_UART_BAUD
#define BOARD_UART_BAUD 1000000u
#endif
#define TX_RING_SIZE 512u /* power of two; 34 worst-case frames */
#define NVIC_ISPR(n) REG32(0xE000E200u + 4u * (n)) /* PM0214 §4.3.4 */

void USART1_IRQHandler(void);

static hil_deframer_t deframer;
static uint8_t tx_ring[TX_RING_SIZE];
static volatile uint16_t tx_head; /* written by send */
static volatile uint16_t tx_tail; /* written by the TXE path */
static uint32_t overruns;
static volatile uint32_t injected_sr; /* PIL: status bits a test asks for (see plant_pil.c) */

static void tx_pump(void)
{
    while (tx_tail != tx_head && (USART_SR(PERIPH_USART1) & USART_SR_TXE)) {
        USART_DR(PERIPH_USART1) = tx_ring[tx_tail];
        tx_tail = (uint16_t)((tx_tail + 1u) & (TX_RING_SIZE - 1u));
    }
    if (tx_tail == tx_head) {
        USART_CR1(PERIPH_USART1) &= ~USART_CR1_TXEIE;
    } else {
        USART_CR1(PERIPH_USART1) |= USART_CR1_TXEIE;
    }
}

void transport_init(void)
{
    RCC_AHB1ENR |= RCC_AHB1ENR_GPIOAEN;
    RCC_APB2ENR |= RCC_APB2ENR_USART1EN;
    GPIO_MODER(PERIPH_GPIOA) = (GPIO_MODER(PERIPH_GPIOA) & ~(0xFu << 18)) |
                               (GPIO_MODE_AF << 18) | (GPIO_MODE_AF << 20);
    GPIO_PUPDR(PERIPH_GPIOA) = (GPIO_PUPDR(PERIPH_GPIOA) & ~(3u << 20)) | (GPIO_PULL_UP << 20);
    GPIO_AFRH(PERIPH_GPIOA) = (GPIO_AFRH(PERIPH_GPIOA) & ~0xFF0u) | (AF_USART1_3 << 4) |
                              (AF_USART1_3 << 8);
    hil_deframer_init(&deframer);
    USART_BRR(PERIPH_USART1) = (BOARD_PCLK2_HZ + BOARD_UART_BAUD / 2u) / BOARD_UART_BAUD;
    USART_CR2(PERIPH_USART1) = 0u;
    USART_CR3(PERIPH_USART1) = 0u;
    USART_CR1(PERIPH_USART1) = USART_CR1_UE | USART_CR1_TE | USART_CR1_RE | USART_CR1_RXNEIE;
    board_irq_enable(IRQ_USART1);
    /* A delimiter first: the host's deframer starts clean (§9.5). */
    tx_ring[tx_head] = HIL_SERIAL_DELIMITER;
    tx_head = (uint16_t)((tx_head + 1u) & (TX_RING_SIZE - 1u));
    tx_pump();
}

bool transport_send(void *ctx, const hil_frame_t *frame)
{
    uint8_t wire[HIL_SERIAL_MAX_WIRE];
    size_t n = hil_serial_encode(frame, wire);
    size_t used = (size_t)((tx_head - tx_tail) & (TX_RING_SIZE - 1u));
    size_t i;
    (void)ctx;
    if (n == 0u || used + n >= TX_RING_SIZE) {
        return false;
    }
    for (i = 0u; i < n; i++) {
        tx_ring[tx_head] = wire[i];
        tx_head = (uint16_t)((tx_head + 1u) & (TX_RING_SIZE - 1u));
    }
    tx_pump();
    return true;
}

void transport_send_polled(const hil_frame_t *frame)
{
    uint8_t wire[HIL_SERIAL_MAX_WIRE];
    size_t n = hil_serial_encode(frame, wire);
    size_t i;
    uint32_t spins;
    for (i = 0u; i < n; i++) {
        for (spins = 0u; !(USART_SR(PERIPH_USART1) & USART_SR_TXE) && spins < 100000u; spins++) {
        }
        USART_DR(PERIPH_USART1) = wire[i];
    }
}

void transport_inject_status(uint32_t sr_bits)
{
    injected_sr |= sr_bits;
    NVIC_ISPR(IRQ_USART1 >> 5) = 1u << (IRQ_USART1 & 31u);
}

uint32_t transport_overruns(void)
{
    return overruns;
}

void USART1_IRQHandler(void)
{
    uint32_t begin = board_cost_begin();
    uint32_t cost;
    bool framed = false;
    uint32_t sr = USART_SR(PERIPH_USART1) | injected_sr;
    injected_sr = 0u;
    if (sr & USART_SR_ORE) {
        /* Reading SR then DR clears ORE (§30.6.1); the byte in DR is kept. */
        overruns++;
        hil_deframer_reset(&deframer);
        (void)hil_card_fault(&g_card, 0u, HIL_FAULT_BUS);
    }
    if (sr & USART_SR_RXNE) {
        hil_frame_t frame;
        uint8_t byte = (uint8_t)USART_DR(PERIPH_USART1);
        if (hil_deframer_push(&deframer, byte, &frame)) {
            plant_on_rx(&frame);
            hil_card_rx(&g_card, &frame);
            framed = true;
        }
    }
    tx_pump();
    cost = board_cost_end(begin);
    if (framed) {
        g_cost.frames++;
        if (cost > g_cost.rx_frame_max) {
            g_cost.rx_frame_max = cost;
        }
    } else if (cost > g_cost.rx_byte_max) {
        g_cost.rx_byte_max = cost;
    }
}
