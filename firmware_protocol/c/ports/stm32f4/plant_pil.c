/*
 * plant_pil.c - the plant side for processor-in-the-loop runs on QEMU's
 * netduinoplus2: the HAL functions that face the rig (encoders, enable,
 * setpoint, limit switches) become exchanges with a plant process on the
 * host (sim_backend/pil_plant.py) through ARM semihosting (QEMU's
 * -semihosting-config enable=on,target=native).
 *
 * Every exchange starts with the card's own clock (board_now_us): the plant
 * first advances its physics to that instant, then applies the request and
 * answers with the limit switches (and, for a latch, the encoder counts). So
 * the physics follows the emulated MCU's time, whatever the host's load.
 * Frames on this link use the card's serial framing (COBS + CRC-16,
 * hil_serial_encode) with ids of their own, 0x700.., one request then its
 * answer; the request ids and layouts are in pil_link.h.
 *
 * Why semihosting and not a second USART (docs/porting.md, "The plant link"):
 * QEMU's USART model takes one received byte at a time, and each costs a
 * round trip between QEMU's I/O thread and its CPU thread; a request is one
 * SYS_WRITE and its answer one or two SYS_READs, each a trap that QEMU's CPU
 * thread serves at once with a read() or write() on a FIFO of the plant's.
 * The trap blocks the emulated CPU until the plant has answered: the wait is
 * in the card's time, as the USART wait was. The card's own transport,
 * USART1, its interrupts and its tick are those of a board image.
 *
 * A plant that closes its end (or an I/O error) is lost: the drive is
 * reported faulty (HIL_FAULT_DRIVE, latched at the next tick) and no further
 * exchange is tried.
 */
#include "board.h"
#include "pil_link.h"
#include "stm32f4_regs.h"

#define PIL_REPLY_TIMEOUT_MS 500u
#define PIL_SR_ORE (1u << 3)
#ifndef PIL_TICK_MS
#define PIL_TICK_MS 10u /* a plant exchange at least this often */
#endif

/* Semihosting operations ("Semihosting for AArch32 and AArch64", ARM, 2.0):
 * BKPT 0xAB on M-profile, r0 = the operation, r1 = its argument block, the
 * result in r0. */
#define SH_SYS_OPEN 0x01u
#define SH_SYS_WRITE 0x05u
#define SH_SYS_READ 0x06u
#define SH_MODE_RB 1u /* fopen "rb": O_RDONLY */
#define SH_MODE_WB 5u /* fopen "wb": O_WRONLY | O_CREAT | O_TRUNC */

/* The plant's FIFOs, relative to QEMU's working directory (sim_backend/pil_card.py). */
static const char to_plant_path[] = "pil-to-plant";
static const char from_plant_path[] = "pil-from-plant";

static hil_deframer_t link_rx;
static uint8_t limits;
static bool lost;
static uint16_t last_sync_seq;
static int32_t counts_cache[HIL_AXIS_COUNT];
static uint32_t wait_counts;
static uint32_t last_tick_us;
static volatile uint8_t cost_requested;
static int32_t to_plant = -1;
static int32_t from_plant = -1;

static int32_t semihost(uint32_t op, const uint32_t *args)
{
    register uint32_t r0 __asm__("r0") = op;
    register const uint32_t *r1 __asm__("r1") = args;
    __asm__ volatile("bkpt 0xAB" : "+r"(r0) : "r"(r1) : "memory");
    return (int32_t)r0;
}

static int32_t sh_open(const char *path, uint32_t len, uint32_t mode)
{
    uint32_t args[3];
    args[0] = (uint32_t)(uintptr_t)path;
    args[1] = mode;
    args[2] = len;
    return semihost(SH_SYS_OPEN, args);
}

/* Bytes written or read, or -1. SYS_WRITE and SYS_READ return the bytes
 * *not* transferred; SYS_READ of nothing (the plant closed its end) is -1
 * here too. */
static int32_t sh_transfer(uint32_t op, int32_t fd, const void *buf, uint32_t len)
{
    uint32_t args[3];
    int32_t left;
    if (fd < 0) {
        return -1;
    }
    args[0] = (uint32_t)fd;
    args[1] = (uint32_t)(uintptr_t)buf;
    args[2] = len;
    left = semihost(op, args);
    if (left < 0 || (uint32_t)left >= len) {
        return -1;
    }
    return (int32_t)(len - (uint32_t)left);
}

static void link_lost(void)
{
    if (!lost) {
        lost = true;
        board_defer_fault(0u, HIL_FAULT_DRIVE);
    }
}

static void link_put_bytes(const uint8_t *wire, size_t n)
{
    size_t done = 0u;
    while (!lost && done < n) {
        int32_t w = sh_transfer(SH_SYS_WRITE, to_plant, &wire[done], (uint32_t)(n - done));
        if (w < 0) {
            link_lost();
        } else {
            done += (size_t)w;
        }
    }
}

static void link_put(const hil_frame_t *frame)
{
    uint8_t wire[HIL_SERIAL_MAX_WIRE];
    link_put_bytes(wire, hil_serial_encode(frame, wire));
}

static void put_u32(uint8_t *p, uint32_t v)
{
    p[0] = (uint8_t)v;
    p[1] = (uint8_t)(v >> 8);
    p[2] = (uint8_t)(v >> 16);
    p[3] = (uint8_t)(v >> 24);
}

static uint32_t get_u32(const uint8_t *p)
{
    return (uint32_t)p[0] | ((uint32_t)p[1] << 8) | ((uint32_t)p[2] << 16) |
           ((uint32_t)p[3] << 24);
}

static int32_t get_i32(const uint8_t *p)
{
    return (int32_t)get_u32(p);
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

/* Read the answer (counts frames, then the STATE frame that ends every
 * answer) from the plant's FIFO: each SYS_READ blocks the emulated CPU until
 * the plant has written something. Bounded by PIL_REPLY_TIMEOUT_MS of card
 * time (a plant that answers with garbage). */
static void link_wait_reply(uint32_t t0_us)
{
    uint8_t buf[32];
    while (!lost) {
        int32_t n = sh_transfer(SH_SYS_READ, from_plant, buf, (uint32_t)sizeof buf);
        int32_t i;
        if (n < 0) {
            link_lost();
            return;
        }
        for (i = 0; i < n; i++) {
            hil_frame_t frame;
            if (hil_deframer_push(&link_rx, buf[i], &frame)) {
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
                    /* an answer is one write of the plant's: nothing follows it */
                    return;
                }
            }
        }
        if (board_now_us() - t0_us > PIL_REPLY_TIMEOUT_MS * 1000u) {
            link_lost();
            return;
        }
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
    link_put(&frame);
    if (answered) {
        uint32_t begin = SYST_CVR;
        uint32_t end;
        link_wait_reply(get_u32(frame.data));
        end = SYST_CVR;
        wait_counts += (begin >= end) ? begin - end : begin + (SYST_RVR + 1u - end);
    }
}

void plant_init(void)
{
    static const uint8_t delimiter = HIL_SERIAL_DELIMITER;
    uint8_t boot[3];
    hil_deframer_init(&link_rx);
    to_plant = sh_open(to_plant_path, (uint32_t)(sizeof to_plant_path - 1u), SH_MODE_WB);
    from_plant = sh_open(from_plant_path, (uint32_t)(sizeof from_plant_path - 1u), SH_MODE_RB);
    if (to_plant < 0 || from_plant < 0) {
        link_lost();
        return;
    }
    boot[0] = BOARD_NODE_ID;
    boot[1] = BOARD_DRIVE_MASK;
    boot[2] = 0u;
    link_put_bytes(&delimiter, 1u); /* the plant's deframer starts clean */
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
