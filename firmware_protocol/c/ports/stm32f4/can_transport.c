/*
 * can_transport.c - CAN1 (bxCAN) as the card's transport, for real boards.
 *
 * Pins (DS8626 table 9): PB8 = CAN1_RX, PB9 = CAN1_TX, AF9, to a 3.3 V
 * transceiver (e.g. SN65HVD230); 120 ohm at both ends of the bus.
 * Bit timing (RM0090 §32.7.7): PCLK1 42 MHz / BRP 3 = 14 time quanta per bit
 * at 1 Mbit/s, TS1 = 11, TS2 = 2: sample point 12/14 = 85.7 %, SJW 1.
 * Filter (RM0090 §32.7.4): bank 0, one 32-bit mask filter that accepts
 * standard data frames whose low 4 id bits are this node's id, into FIFO 0.
 * Transmit (RM0090 §32.7.1): TXFP = 0, so the three mailboxes go out by id
 * priority (an EStop's Ack or a FaultEvent overtakes feedback); frames that
 * find no free mailbox wait in a 32-frame ring that the TX-empty interrupt
 * drains. Faults: an RX FIFO overrun and bus-off latch HIL_FAULT_BUS (every
 * drive off); ABOM recovers the bus, the fault stays latched until the host
 * clears it. QEMU does not model bxCAN: this file is compiled, not run, by
 * the PIL tests.
 */
#include "board.h"
#include "stm32f4_regs.h"

#define CAN_TX_RING 32u /* power of two */
#define CAN_WAIT_LOOPS 1000000u
#define CAN_TSR_RQCP_ALL ((1u << 0) | (1u << 8) | (1u << 16))
#define CAN_MSR_ERRI (1u << 2)

void CAN1_TX_IRQHandler(void);
void CAN1_RX0_IRQHandler(void);
void CAN1_SCE_IRQHandler(void);

static hil_frame_t tx_ring[CAN_TX_RING];
static volatile uint8_t tx_head;
static volatile uint8_t tx_tail;

static bool mailbox_put(const hil_frame_t *f)
{
    uint32_t tsr = CAN_TSR;
    uint32_t box;
    if (!(tsr & CAN_TSR_TME_ANY)) {
        return false;
    }
    box = (tsr >> CAN_TSR_CODE_SHIFT) & 3u; /* the free mailbox CODE points to */
    CAN_TDTR(box) = f->dlc;
    CAN_TDLR(box) = (uint32_t)f->data[0] | ((uint32_t)f->data[1] << 8) |
                    ((uint32_t)f->data[2] << 16) | ((uint32_t)f->data[3] << 24);
    CAN_TDHR(box) = (uint32_t)f->data[4] | ((uint32_t)f->data[5] << 8) |
                    ((uint32_t)f->data[6] << 16) | ((uint32_t)f->data[7] << 24);
    CAN_TIR(box) = ((uint32_t)f->id << 21) | CAN_TIR_TXRQ;
    return true;
}

void transport_init(void)
{
    uint32_t n;
    RCC_AHB1ENR |= RCC_AHB1ENR_GPIOBEN;
    RCC_APB1ENR |= RCC_APB1ENR_CAN1EN;
    GPIO_MODER(PERIPH_GPIOB) = (GPIO_MODER(PERIPH_GPIOB) & ~(0xFu << 16)) |
                               (GPIO_MODE_AF << 16) | (GPIO_MODE_AF << 18);
    GPIO_AFRH(PERIPH_GPIOB) = (GPIO_AFRH(PERIPH_GPIOB) & ~0xFFu) | AF_CAN1_2 | (AF_CAN1_2 << 4);
    CAN_MCR = CAN_MCR_INRQ; /* leave sleep, request initialisation */
    for (n = 0u; !(CAN_MSR & CAN_MSR_INAK) && n < CAN_WAIT_LOOPS; n++) {
    }
    CAN_MCR = CAN_MCR_INRQ | CAN_MCR_ABOM; /* TXFP = 0: by id priority */
    CAN_BTR = (3u - 1u) | ((11u - 1u) << 16) | ((2u - 1u) << 20) | (0u << 24);
    CAN_FMR |= CAN_FMR_FINIT;
    CAN_FA1R &= ~1u;
    CAN_FM1R &= ~1u;  /* mask mode */
    CAN_FS1R |= 1u;   /* 32 bit */
    CAN_FFA1R &= ~1u; /* FIFO 0 */
    CAN_FR1(0u) = (uint32_t)BOARD_NODE_ID << 21;
    CAN_FR2(0u) = (0xFu << 21) | CAN_RIR_IDE | CAN_RIR_RTR;
    CAN_FA1R |= 1u;
    CAN_FMR &= ~CAN_FMR_FINIT;
    CAN_IER = CAN_IER_TMEIE | CAN_IER_FMPIE0 | CAN_IER_FOVIE0 | CAN_IER_BOFIE | CAN_IER_ERRIE;
    board_irq_enable(IRQ_CAN1_TX);
    board_irq_enable(IRQ_CAN1_RX0);
    board_irq_enable(IRQ_CAN1_SCE);
    CAN_MCR &= ~CAN_MCR_INRQ; /* normal mode once 11 recessive bits are seen */
    for (n = 0u; (CAN_MSR & CAN_MSR_INAK) && n < CAN_WAIT_LOOPS; n++) {
    }
}

bool transport_send(void *ctx, const hil_frame_t *frame)
{
    uint8_t next = (uint8_t)((tx_head + 1u) & (CAN_TX_RING - 1u));
    (void)ctx;
    if (frame->id > HIL_MAX_ARBITRATION_ID || frame->dlc > HIL_MAX_DLC) {
        return false;
    }
    if (tx_head == tx_tail && mailbox_put(frame)) {
        return true;
    }
    if (next == tx_tail) {
        return false;
    }
    tx_ring[tx_head] = *frame;
    tx_head = next;
    return true;
}

void transport_send_polled(const hil_frame_t *frame)
{
    uint32_t n;
    for (n = 0u; !mailbox_put(frame) && n < CAN_WAIT_LOOPS; n++) {
    }
}

void transport_inject_status(uint32_t sr_bits)
{
    (void)sr_bits;
}

void CAN1_TX_IRQHandler(void)
{
    CAN_TSR = CAN_TSR_RQCP_ALL; /* acknowledge the completed requests */
    while (tx_tail != tx_head && mailbox_put(&tx_ring[tx_tail])) {
        tx_tail = (uint8_t)((tx_tail + 1u) & (CAN_TX_RING - 1u));
    }
}

void CAN1_RX0_IRQHandler(void)
{
    uint32_t begin = board_cost_begin();
    uint32_t cost;
    if (CAN_RF0R & CAN_RF0R_FOVR0) {
        CAN_RF0R = CAN_RF0R_FOVR0;
        (void)hil_card_fault(&g_card, 0u, HIL_FAULT_BUS);
    }
    while (CAN_RF0R & CAN_RF0R_FMP0_MASK) {
        uint32_t rir = CAN_RI0R;
        uint32_t lo = CAN_RDL0R;
        uint32_t hi = CAN_RDH0R;
        uint32_t dlc = CAN_RDT0R & 0xFu;
        CAN_RF0R = CAN_RF0R_RFOM0;
        if (!(rir & (CAN_RIR_IDE | CAN_RIR_RTR))) {
            hil_frame_t f;
            f.id = (uint16_t)(rir >> 21);
            f.dlc = (uint8_t)(dlc > HIL_MAX_DLC ? HIL_MAX_DLC : dlc);
            f.data[0] = (uint8_t)lo;
            f.data[1] = (uint8_t)(lo >> 8);
            f.data[2] = (uint8_t)(lo >> 16);
            f.data[3] = (uint8_t)(lo >> 24);
            f.data[4] = (uint8_t)hi;
            f.data[5] = (uint8_t)(hi >> 8);
            f.data[6] = (uint8_t)(hi >> 16);
            f.data[7] = (uint8_t)(hi >> 24);
            plant_on_rx(&f);
            hil_card_rx(&g_card, &f);
            g_cost.frames++;
        }
    }
    cost = board_cost_end(begin);
    if (cost > g_cost.rx_frame_max) {
        g_cost.rx_frame_max = cost;
    }
}

void CAN1_SCE_IRQHandler(void)
{
    CAN_MSR = CAN_MSR_ERRI;
    if (CAN_ESR & CAN_ESR_BOFF) {
        (void)hil_card_fault(&g_card, 0u, HIL_FAULT_BUS);
    }
}

uint32_t transport_overruns(void)
{
    return 0u;
}
