/*
 * pil_link.h - the frames between the PIL card (plant_pil.c) and the plant
 * process on the host (sim_backend/pil_plant.py, which mirrors these ids).
 *
 * Serial framing as PROTOCOL.md §9 (COBS, CRC-16), little-endian fields,
 * carried by semihosting on two FIFOs (plant_pil.c). Every request starts
 * with the card's clock, now_us u32. TICK, LATCH and BOOT are answered, the
 * others not (the plant applies them in order); the last frame of an answer
 * has PIL_ID_END set, and the plant writes an answer whole. A latch of a rig
 * with two encoders is answered by one 11-byte frame (DELTA01) while the
 * counts moved less than 2^15 since the last latch, else by one of 15.
 */
#ifndef PIL_LINK_H
#define PIL_LINK_H

/* card -> plant */
#define PIL_ID_TICK 0x700u     /* now_us */
#define PIL_ID_LATCH 0x701u    /* now_us, seq u16 (the Sync being answered) */
#define PIL_ID_ENABLE 0x702u   /* now_us, axis u8, enable u8 */
#define PIL_ID_EVENT 0x703u    /* now_us, kind, axis | mask << 4, code, cause | reason << 4 */
#define PIL_ID_BOOT 0x704u     /* now_us, node_id, drive_mask, 0 */
#define PIL_ID_FATAL 0x705u    /* now_us, reason (board_fatal); no answer */
#define PIL_ID_COST 0x706u     /* rx_frame, rx_byte, tick max, frames: u16 each (board_cost_t),
                                  no now_us; sent once when asked, then the maxima restart */
#define PIL_ID_SETPOINT 0x710u /* | axis << 1 | mode: now_us, setpoint_micro i32 */

/* plant -> card */
#define PIL_ID_END 0x008u      /* the last frame of an answer */
#define PIL_ID_COUNTS01 0x781u /* counts of axes 0, 1: i32, i32 (LATCH; | END: axes 2, 3 are 0) */
#define PIL_ID_COUNTS23 0x78Au /* counts of axes 2, 3 (always END) */
#define PIL_ID_DELTA01 0x78Bu  /* i16, i16: axes 0, 1 since the last latch, 2 and 3 are 0 (END);
                                  4 bytes fewer into the MCU than COUNTS01 */
#define PIL_ID_STATE 0x788u    /* limits u8 (hil_card.h bits), inject u8 (TICK, BOOT) */

/* STATE.inject: a test asks the port to fail (processor-in-the-loop only) */
#define PIL_INJECT_NONE 0u
#define PIL_INJECT_UART_OVERRUN 1u /* USART1 as if ORE were set */
#define PIL_INJECT_HARDFAULT 2u    /* an undefined instruction */
#define PIL_INJECT_REPORT_COST 3u  /* not a fault: send PIL_ID_COST at the next tick */

#endif /* PIL_LINK_H */
