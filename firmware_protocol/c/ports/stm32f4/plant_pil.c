/*
 * plant_pil.c - the plant side for processor-in-the-loop runs on QEMU's
 * netduinoplus2: the HAL functions that face the rig (encoders, enable,
 * setpoint, limit switches) become exchanges with a plant process on the
 * host (sim_backend/pil_plant.py) over USART2, polled.
 *
 * Every exchange starts with the card's own clock (board_now_us): the plant
 * first advances its physics to that instant, then applies the request and
 * answers with the limit switches (and, for a latch, the encoder counts). So
 * the physics follows the emulated MCU's time, whatever the host's load.
 * Frames on this link use the card's serial framing (COBS + CRC-16,
 * hil_serial_encode) with ids of their own, 0x700.., one request then its
 * answer; the request ids and layouts are in pil_link.h.
 *
 * A plant that does not answer within PIL_REPLY_TIMEOUT_MS of card time is
 * lost: the drive is reported faulty (HIL_FAULT_DRIVE, latched at the next
 * tick) and no further exchange is tried.
 */
#include "board.h"
#include "pil_link.h"
#include "stm32f4_regs.h"

#define PIL_REPLY_TIMEOUT_MS 500u
#define PIL_SR_ORE (1u << 3)
#define PIL_RX_RING 64u          /* power of two */
#define PIL_LINK_PRIORITY 0x40u  /* above BOARD_IRQ_PRIORITY */
#ifndef PIL_TICK_MS
#define PIL_TICK_MS 10u          /* a plant exchange at least this often */
#endif
#define TIM_DIER(t) REG32((t) + 0x0Cu) /* RM0090 §18.4.4 */
#define TIM_DIER_UIE (1u << 0)
#define TIM_SR(t) REG32((t) + 0x10u)   /* RM0090 §18.4.5 */

static hil_deframer_t link_rx;
static uint8_t limits;
static bool lost;
static uint16_t last_sync_seq;
static int32_t counts_cache[HIL_AXIS_COUNT];
static uint32_t last_exchange_us;
static uint32_t last_tick_us;
static uint32_t wait_counts;
static volatile uint8_t cost_requested;

static void link_put(const hil_frame_t *frame)
{
    uint8_t wire[HIL_SERIAL_MAX_WIRE];
    size_t n = hil_serial_encode(frame, wire);
    size_t i;
    uint32_t spins;
    for (i = 0u; i < n; i++) {
        for (spins = 0u; !(USART_SR(PERIPH_USART2) & USART_SR_TXE) && spins < 1000000u; spins++) {
        }
        USART_DR(PERIPH_USART2) = wire[i];
    }
}

static void put_u32(uint8_t *p, uint32_t v)
{
    p[0] = (uint8_t)v;
    p[1] = (uint8_t)(v >> 8);
    p[2] = (uint8_t)(v >> 16);
    p[3] = (uint8_t)(v >> 24);
}

static int32_t get_i32(const uint8_t *p)
{
    uint32_t v = (uint32_t)p[0] | ((uint32_t)p[1] << 8) | ((uint32_t)p[2] << 16) |
                 ((uint32_t)p[3] << 24);
    return (int32_t)v;
}

static void on_inject(uint8_t what)
{
    if (what == PIL_INJECT_REPORT_COST) {
        cost_requested = 1u;
    } else if (what == PIL_INJECT_UART_OVERRUN) {
        transport_inject_status(PIL_SR_ORE);
    } else if (what == PIL_INJECT_HARDFAULT) {
        /* A real fault of the core: an undefined instruction, escalated to
         * HardFault (UsageFault is not enabled), whose handler must take the
         * drive down. */
        __asm__ volatile("udf #0");
    }
}

/* The answer's bytes, from the USART2 interrupt (it preempts the card's
 * handlers but touches nothing of the card). */
void USART2_IRQHandler(void);
void TIM2_IRQHandler(void);

static volatile uint8_t rx_ring[PIL_RX_RING];
static volatile uint16_t rx_head;
static uint16_t rx_tail;

void USART2_IRQHandler(void)
{
    /* One byte an entry: QEMU's model holds the next until DR is read, and
     * every status read wakes its I/O thread (a loop would read it twice). */
    if (USART_SR(PERIPH_USART2) & USART_SR_RXNE) {
        rx_ring[rx_head] = (uint8_t)USART_DR(PERIPH_USART2);
        rx_head = (uint16_t)((rx_head + 1u) & (PIL_RX_RING - 1u));
    }
}

/* TIM2's update interrupt, every millisecond at the link's priority: it wakes
 * the wait below from WFI, so that a byte that came just before the WFI, or
 * no answer at all, is seen within a millisecond. */
void TIM2_IRQHandler(void)
{
    TIM_SR(PERIPH_TIM2) = 0u;
}

/* Wait for the answer (counts frames, then the STATE frame that ends every
 * answer), sleeping in WFI between bytes: QEMU then idles the emulated CPU
 * and its I/O thread delivers the bytes at once (a polling loop competes with
 * it for its lock; measured 4x slower). Bounded by PIL_REPLY_TIMEOUT_MS. */
static void link_wait_reply(uint32_t t0_us)
{
    while (!lost) {
        while (rx_tail != rx_head) {
            hil_frame_t frame;
            uint8_t byte = rx_ring[rx_tail];
            rx_tail = (uint16_t)((rx_tail + 1u) & (PIL_RX_RING - 1u));
            if (hil_deframer_push(&link_rx, byte, &frame)) {
                uint16_t id = (uint16_t)(frame.id & ~PIL_ID_END);
                if (id == PIL_ID_COUNTS01 && frame.dlc == 8u) {
                    counts_cache[0] = get_i32(&frame.data[0]);
                    counts_cache[1] = get_i32(&frame.data[4]);
                    counts_cache[2] = 0;
                    counts_cache[3] = 0;
                } else if (frame.id == PIL_ID_DELTA01 && frame.dlc == 4u) {
                    /* axes 0, 1 moved by less than 2^15 since the last latch */
                    counts_cache[0] += (int16_t)(uint16_t)(frame.data[0] | (frame.data[1] << 8));
                    counts_cache[1] += (int16_t)(uint16_t)(frame.data[2] | (frame.data[3] << 8));
                    counts_cache[2] = 0;
                    counts_cache[3] = 0;
                } else if (frame.id == PIL_ID_COUNTS23 && frame.dlc == 8u) {
                    counts_cache[2] = get_i32(&frame.data[0]);
                    counts_cache[3] = get_i32(&frame.data[4]);
                } else if (frame.id == PIL_ID_STATE && frame.dlc == 2u) {
                    limits = frame.data[0];
                    on_inject(frame.data[1]);
                }
                if (frame.id & PIL_ID_END) {
                    return;
                }
            }
        }
        if (board_now_us() - t0_us > PIL_REPLY_TIMEOUT_MS * 1000u) {
            lost = true;
            board_defer_fault(0u, HIL_FAULT_DRIVE);
            return;
        }
        __asm__ volatile("wfi");
    }
}

static void exchange(uint16_t id, const uint8_t *payload, uint8_t len, bool answered)
{
    hil_frame_t frame;
    uint8_t i;
    if (lost) {
        return;
    }
    frame.id = id;
    frame.dlc = (uint8_t)(4u + len);
    put_u32(frame.data, board_now_us());
    for (i = 0u; i < len; i++) {
        frame.data[4u + i] = payload[i];
    }
    last_exchange_us = board_now_us();
    link_put(&frame);
    if (answered) {
        uint32_t begin = SYST_CVR;
        uint32_t end;
        link_wait_reply(last_exchange_us);
        end = SYST_CVR;
        wait_counts += (begin >= end) ? begin - end : begin + (SYST_RVR + 1u - end);
    }
}

void plant_init(void)
{
    uint8_t boot[3];
    RCC_APB1ENR |= RCC_APB1ENR_USART2EN;
    hil_deframer_init(&link_rx);
    USART_BRR(PERIPH_USART2) = (BOARD_PCLK1_HZ + 500000u) / 1000000u;
    USART_CR1(PERIPH_USART2) = USART_CR1_UE | USART_CR1_TE | USART_CR1_RE | USART_CR1_RXNEIE;
    NVIC_IPR_BYTE(IRQ_USART2) = PIL_LINK_PRIORITY;
    NVIC_ISER(IRQ_USART2 >> 5) = 1u << (IRQ_USART2 & 31u);
    /* TIM2: 1 kHz update interrupt (QEMU's timer model counts 1 GHz). */
    RCC_APB1ENR |= RCC_APB1ENR_TIM2EN;
    TIM_PSC(PERIPH_TIM2) = 999u;
    TIM_ARR(PERIPH_TIM2) = 999u;
    TIM_EGR(PERIPH_TIM2) = TIM_EGR_UG;
    TIM_SR(PERIPH_TIM2) = 0u;
    /* Always on: QEMU's timer model stops re-arming its alarm after an update
     * with UIE clear, so a wake-up enabled only while waiting can be lost. */
    TIM_DIER(PERIPH_TIM2) = TIM_DIER_UIE;
    TIM_CR1(PERIPH_TIM2) = TIM_CR1_CEN;
    NVIC_IPR_BYTE(IRQ_TIM2) = PIL_LINK_PRIORITY;
    NVIC_ISER(IRQ_TIM2 >> 5) = 1u << (IRQ_TIM2 & 31u);
    boot[0] = BOARD_NODE_ID;
    boot[1] = BOARD_DRIVE_MASK;
    boot[2] = 0u;
    USART_DR(PERIPH_USART2) = HIL_SERIAL_DELIMITER; /* the plant's deframer starts clean */
    exchange(PIL_ID_BOOT, boot, 3u, true);
}

uint8_t plant_read_limits(void *ctx)
{
    (void)ctx;
    return limits;
}

void plant_latch_encoders(void *ctx, int32_t counts[HIL_AXIS_COUNT])
{
    uint8_t seq[2];
    uint8_t axis;
    (void)ctx;
    seq[0] = (uint8_t)last_sync_seq;
    seq[1] = (uint8_t)(last_sync_seq >> 8);
    exchange(PIL_ID_LATCH, seq, 2u, true);
    for (axis = 0u; axis < HIL_AXIS_COUNT; axis++) {
        counts[axis] = counts_cache[axis];
    }
}

void plant_drive_enable(void *ctx, uint8_t axis, bool enable)
{
    uint8_t req[2];
    (void)ctx;
    req[0] = axis;
    req[1] = enable ? 1u : 0u;
    exchange(PIL_ID_ENABLE, req, 2u, false);
}

void plant_drive_setpoint(void *ctx, uint8_t axis, uint8_t mode, int32_t setpoint_micro)
{
    uint8_t req[4];
    (void)ctx;
    put_u32(req, (uint32_t)setpoint_micro);
    exchange((uint16_t)(PIL_ID_SETPOINT | ((axis & 3u) << 1) | (mode & 1u)), req, 4u, false);
}

void plant_event(void *ctx, const hil_event_t *event)
{
    uint8_t req[4];
    (void)ctx;
    req[0] = event->kind;
    req[1] = (uint8_t)(event->axis | (event->mask << 4));
    req[2] = event->code;
    req[3] = (uint8_t)(event->cause | (event->reason << 4));
    exchange(PIL_ID_EVENT, req, 4u, false);
}

uint32_t plant_wait_counts(void)
{
    return wait_counts;
}

static uint16_t sat16(uint32_t v)
{
    return (uint16_t)(v > 0xFFFFu ? 0xFFFFu : v);
}

static void report_cost(void)
{
    hil_frame_t frame;
    uint16_t v[4];
    uint8_t i;
    v[0] = sat16(g_cost.rx_frame_max);
    v[1] = sat16(g_cost.rx_byte_max);
    v[2] = sat16(g_cost.tick_max);
    v[3] = sat16(g_cost.frames);
    frame.id = PIL_ID_COST;
    frame.dlc = 8u;
    for (i = 0u; i < 4u; i++) {
        frame.data[2u * i] = (uint8_t)v[i];
        frame.data[2u * i + 1u] = (uint8_t)(v[i] >> 8);
    }
    link_put(&frame);
    g_cost.rx_frame_max = 0u;
    g_cost.rx_byte_max = 0u;
    g_cost.tick_max = 0u;
    g_cost.frames = 0u;
}

void plant_tick(uint32_t now_us)
{
    if (cost_requested) {
        cost_requested = 0u;
        report_cost();
    }
    if (now_us - last_tick_us >= PIL_TICK_MS * 1000u) {
        last_tick_us = now_us;
        exchange(PIL_ID_TICK, NULL, 0u, true);
    }
}

void plant_on_rx(const hil_frame_t *frame)
{
    if (HIL_FUNCTION_OF(frame->id) == HIL_FN_SYNC && frame->dlc == HIL_DLC_SYNC) {
        last_sync_seq = (uint16_t)(frame->data[0] | (frame->data[1] << 8));
    }
}

void plant_all_off(uint8_t reason)
{
    hil_frame_t frame;
    /* No answer awaited: the card is halting. */
    frame.id = PIL_ID_FATAL;
    frame.dlc = 5u;
    put_u32(frame.data, board_now_us());
    frame.data[4] = reason;
    link_put(&frame);
}
