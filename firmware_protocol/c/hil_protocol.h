/*
 * hil_protocol.h - the motion card's wire protocol v1.0 in portable C99.
 *
 * Normative text: firmware_protocol/PROTOCOL.md (cited as "§n"); the Python
 * reference is firmware_protocol/codec.py and serial_framing.py, and
 * tests/firmware_protocol/test_c_codec.py proves that this file agrees with
 * both, and with motion_card.dbc, frame for frame.
 *
 * No heap, no floating point, no libc beyond <stdint.h>, <stddef.h> and
 * <stdbool.h>: it builds with -ffreestanding for a microcontroller.
 * Every function is reentrant (no static state); the only data is the const
 * CRC table.
 */
#ifndef HIL_PROTOCOL_H
#define HIL_PROTOCOL_H

#include <stdbool.h>
#include <stddef.h>
#include <stdint.h>

#ifdef __cplusplus
extern "C" {
#endif

/* --- constants (§1, §2, §3, §7) ------------------------------------------ */

#define HIL_PROTO_MAJOR 1u
#define HIL_PROTO_MINOR 1u /* 1.1: the homing mode (§6.9) */
#define HIL_BITRATE 1000000u            /* nominal CAN bit rate, bit/s */
#define HIL_AXIS_COUNT 4u               /* axes per card, 0..3 */
#define HIL_AXIS_MASK_ALL 0x0Fu         /* every axis bit; bits 4..7 invalid */
#define HIL_NODE_ID_MIN 1u
#define HIL_NODE_ID_MAX 15u             /* node 0 is reserved */
#define HIL_FUNCTION_MAX 0x7Fu          /* 7-bit function codes */
#define HIL_MAX_ARBITRATION_ID 0x7FFu   /* 11-bit standard ids only */
#define HIL_MAX_DLC 8u
#define HIL_SEQ_MODULO 65536ul          /* seq is k mod 65536 */
/* Command.setpoint_micro is in 1e-6 m/s^2 or 1e-6 m/s: this many units per SI
 * unit (SETPOINT_SCALE = 1e-6 in Python). Integer on purpose: the codec has
 * no floating point; the port converts to its own amplifier units. */
#define HIL_SETPOINT_UNITS_PER_SI 1000000l
#define HIL_WATCHDOG_MIN_MS 10u
#define HIL_WATCHDOG_MAX_MS 60000u
#define HIL_WATCHDOG_DEFAULT_MS 100u    /* after boot, §6.2 */
#define HIL_HOMING_SPEED_MAX_MICRO 100000l /* homing mode: |velocity| <= 0.1 m/s, §6.9 */
#define HIL_HEARTBEAT_PERIOD_US 100000u /* 10 Hz, §6.7 */
#define HIL_STATUS_RESERVED_MASK 0xC0u  /* AxisFeedback.status bits 6, 7 */

/* CAN id = (function << 4) | node_id (§2). */
#define HIL_CAN_ID(function, node) ((uint16_t)((((unsigned)(function)) << 4) | ((unsigned)(node) & 0xFu)))
#define HIL_FUNCTION_OF(can_id) ((uint8_t)(((unsigned)(can_id) >> 4) & 0x7Fu))
#define HIL_NODE_OF(can_id) ((uint8_t)((unsigned)(can_id) & 0xFu))

/* --- function codes (MessageId, §3) -------------------------------------- */

#define HIL_FN_ESTOP 0x01u
#define HIL_FN_SYNC 0x02u
#define HIL_FN_FAULT_EVENT 0x03u
#define HIL_FN_AXIS_FEEDBACK_0 0x10u /* + axis, 0x10..0x13 */
#define HIL_FN_AXIS_FEEDBACK_1 0x11u
#define HIL_FN_AXIS_FEEDBACK_2 0x12u
#define HIL_FN_AXIS_FEEDBACK_3 0x13u
#define HIL_FN_FEEDBACK_TIME 0x14u
#define HIL_FN_COMMAND 0x18u
#define HIL_FN_HELLO 0x20u
#define HIL_FN_HELLO_REPLY 0x21u
#define HIL_FN_AXIS_ENABLE 0x22u
#define HIL_FN_CLEAR_FAULT 0x23u
#define HIL_FN_SET_WATCHDOG 0x24u
#define HIL_FN_ACK 0x25u
#define HIL_FN_HOMING 0x26u /* protocol 1.1 */
#define HIL_FN_HOST_HEARTBEAT 0x30u
#define HIL_FN_CARD_HEARTBEAT 0x31u

/* Payload length of each message (DLC, §3); every message has a fixed one. */
#define HIL_DLC_ESTOP 1u
#define HIL_DLC_SYNC 2u
#define HIL_DLC_FAULT_EVENT 6u
#define HIL_DLC_AXIS_FEEDBACK 8u
#define HIL_DLC_FEEDBACK_TIME 8u
#define HIL_DLC_COMMAND 8u
#define HIL_DLC_HELLO 2u
#define HIL_DLC_HELLO_REPLY 7u
#define HIL_DLC_AXIS_ENABLE 2u
#define HIL_DLC_CLEAR_FAULT 1u
#define HIL_DLC_SET_WATCHDOG 2u
#define HIL_DLC_ACK 4u
#define HIL_DLC_HOMING 2u
#define HIL_DLC_HOST_HEARTBEAT 1u
#define HIL_DLC_CARD_HEARTBEAT 4u

/* --- enums and flags (§4) ------------------------------------------------ */

/* StatusFlags (AxisFeedback.status) */
#define HIL_STATUS_ENABLED 0x01u
#define HIL_STATUS_LIMIT_MIN 0x02u
#define HIL_STATUS_LIMIT_MAX 0x04u
#define HIL_STATUS_WATCHDOG 0x08u
#define HIL_STATUS_ESTOP 0x10u
#define HIL_STATUS_FAULT 0x20u

/* FaultCode */
#define HIL_FAULT_NONE 0u
#define HIL_FAULT_WATCHDOG 1u
#define HIL_FAULT_LIMIT_MIN 2u
#define HIL_FAULT_LIMIT_MAX 3u
#define HIL_FAULT_ESTOP 4u
#define HIL_FAULT_DRIVE 5u  /* amplifier / over-current */
#define HIL_FAULT_BUS 6u    /* card-side CAN error: bus-off or overrun */
#define HIL_FAULT_REBOOT 7u /* reserved in v1 (§6.7) */
#define HIL_FAULT_MAX 7u

/* CardState */
#define HIL_STATE_BOOT 0u
#define HIL_STATE_READY 1u
#define HIL_STATE_RUNNING 2u
#define HIL_STATE_FAULT 3u
#define HIL_STATE_MAX 3u

/* CommandMode */
#define HIL_MODE_ACCELERATION 0u /* setpoint in 1e-6 m/s^2 */
#define HIL_MODE_VELOCITY 1u     /* setpoint in 1e-6 m/s */
#define HIL_MODE_MAX 1u

/* AckResult */
#define HIL_ACK_OK 0u
#define HIL_ACK_REJECTED 1u
#define HIL_ACK_BAD_ARGUMENT 2u
#define HIL_ACK_FAULT_ACTIVE 3u
#define HIL_ACK_MAX 3u

/* --- results ------------------------------------------------------------- */

#define HIL_OK 0
#define HIL_ERR_ID (-1)       /* not an 11-bit id */
#define HIL_ERR_NODE (-2)     /* node id 0 (decode) or outside 1..15 (encode) */
#define HIL_ERR_FUNCTION (-3) /* unknown function code */
#define HIL_ERR_LENGTH (-4)   /* payload length is not the message's DLC */
#define HIL_ERR_RANGE (-5)    /* a field out of range, an unknown enum value, reserved bits */
#define HIL_ERR_ARG (-6)      /* a NULL pointer */

/* Serial framing (§9.5): why a segment was dropped. */
#define HIL_SERIAL_OVERSIZE (-10)
#define HIL_SERIAL_COBS (-11)
#define HIL_SERIAL_MALFORMED (-12)
#define HIL_SERIAL_CRC (-13)

/* --- frames and messages ------------------------------------------------- */

/* One classic CAN data frame: 11-bit id, dlc 0..8 bytes of data. */
typedef struct hil_frame {
    uint16_t id;
    uint8_t dlc;
    uint8_t data[HIL_MAX_DLC];
} hil_frame_t;

typedef struct { uint8_t reason; } hil_estop_t;                 /* §3.1 */
typedef struct { uint16_t seq; } hil_sync_t;                    /* §3.2 */
typedef struct {                                                /* §3.3 */
    uint8_t axis;
    uint8_t fault;
    uint32_t card_time_us;
} hil_fault_event_t;
typedef struct { /* §3.4; axis is not in the payload: it is function - 0x10 */
    uint8_t axis;
    int32_t count;
    uint16_t seq;
    uint8_t status;
    uint8_t fault;
} hil_axis_feedback_t;
typedef struct {                                                /* §3.5 */
    uint16_t seq;
    uint32_t card_time_us;
    uint8_t boot_counter;
    uint8_t state;
} hil_feedback_time_t;
typedef struct {                                                /* §3.6 */
    uint16_t seq;
    uint8_t axis;
    uint8_t mode;
    int32_t setpoint_micro;
} hil_command_t;
typedef struct { uint8_t proto_major, proto_minor; } hil_hello_t; /* §3.7 */
typedef struct {                                                /* §3.8 */
    uint8_t proto_major, proto_minor;
    uint8_t fw_major, fw_minor, fw_patch;
    uint8_t axis_count;
    uint8_t boot_counter;
} hil_hello_reply_t;
typedef struct { uint8_t axis_mask, enable; } hil_axis_enable_t; /* §3.9 */
typedef struct { uint8_t axis_mask; } hil_clear_fault_t;        /* §3.10 */
typedef struct { uint16_t timeout_ms; } hil_set_watchdog_t;     /* §3.11 */
typedef struct {                                                /* §3.12 */
    uint8_t function;
    uint8_t result;
    uint16_t detail;
} hil_ack_t;
typedef struct { uint8_t axis_mask, on; } hil_homing_t;         /* §3.13 */
typedef struct { uint8_t counter; } hil_host_heartbeat_t;       /* §3.14 */
typedef struct {                                                /* §3.15 */
    uint8_t counter, state, fault_mask, boot_counter;
} hil_card_heartbeat_t;

/* Any message: `function` selects the member of `u` (HIL_FN_*). For
 * AxisFeedback, any of 0x10..0x13 selects `u.axis_feedback` and its `axis`
 * field gives the function that is sent; hil_decode sets both. */
typedef struct hil_msg {
    uint8_t function;
    uint8_t node_id;
    union {
        hil_estop_t estop;
        hil_sync_t sync;
        hil_fault_event_t fault_event;
        hil_axis_feedback_t axis_feedback;
        hil_feedback_time_t feedback_time;
        hil_command_t command;
        hil_hello_t hello;
        hil_hello_reply_t hello_reply;
        hil_axis_enable_t axis_enable;
        hil_clear_fault_t clear_fault;
        hil_homing_t homing;
        hil_set_watchdog_t set_watchdog;
        hil_ack_t ack;
        hil_host_heartbeat_t host_heartbeat;
        hil_card_heartbeat_t card_heartbeat;
    } u;
} hil_msg_t;

/* The DLC of a function code, or -1 if the function is not assigned. */
int hil_dlc_of(uint8_t function);

/* Encode `msg` for node msg->node_id into `out`. Returns HIL_OK, or
 * HIL_ERR_NODE, HIL_ERR_FUNCTION, HIL_ERR_RANGE (a field out of range, as
 * firmware_protocol.encode refuses it), HIL_ERR_ARG; `out` is then untouched. */
int hil_encode(const hil_msg_t *msg, hil_frame_t *out);

/* Decode one frame. Returns HIL_OK, or the first failing check, in the order
 * of firmware_protocol.decode: HIL_ERR_ID, HIL_ERR_NODE, HIL_ERR_FUNCTION,
 * HIL_ERR_LENGTH, HIL_ERR_RANGE (HIL_ERR_ARG for NULL). A frame that fails is
 * malformed and MUST be dropped (§1). */
int hil_decode(const hil_frame_t *frame, hil_msg_t *out);

/* --- serial framing (§9) ------------------------------------------------- */

#define HIL_SERIAL_DELIMITER 0x00u
#define HIL_SERIAL_MIN_RAW 5u      /* arb_id u16 + dlc u8 + CRC u16 */
#define HIL_SERIAL_MAX_RAW 13u     /* with 8 data bytes */
#define HIL_SERIAL_MAX_ENCODED 14u /* COBS adds one byte; no delimiter */
#define HIL_SERIAL_MAX_WIRE 15u    /* delimiter included */
#define HIL_CRC16_INIT 0xFFFFu
#define HIL_CRC16_POLY 0x1021u
#define HIL_CRC16_CHECK 0x29B1u    /* CRC of "123456789" */

/* CRC-16/CCITT-FALSE of `len` bytes, continuing from `crc` (HIL_CRC16_INIT to start). */
uint16_t hil_crc16(const uint8_t *data, size_t len, uint16_t crc);

/* Frame `frame` for a byte stream into `out` (COBS, CRC, trailing 0x00).
 * Returns the number of bytes written, frame->dlc + 7, or 0 if the id is not
 * 11-bit or dlc > 8. */
size_t hil_serial_encode(const hil_frame_t *frame, uint8_t out[HIL_SERIAL_MAX_WIRE]);

/* Decode one segment (the bytes between two delimiters, without them).
 * Returns HIL_OK or why it is dropped, checked in the order of §9.5:
 * HIL_SERIAL_OVERSIZE, HIL_SERIAL_COBS (also for a 0x00 inside),
 * HIL_SERIAL_MALFORMED (short), HIL_SERIAL_CRC, HIL_SERIAL_MALFORMED (dlc or
 * id); HIL_ERR_ARG for NULL pointers. An empty segment is HIL_SERIAL_MALFORMED
 * here; the deframer ignores empty segments as idle fill. */
int hil_serial_decode(const uint8_t *segment, size_t len, hil_frame_t *out);

/* Streaming receiver: one byte at a time (e.g. from a UART ISR or a DMA
 * ring). Bounded: it holds at most HIL_SERIAL_MAX_ENCODED bytes. */
typedef struct hil_deframer {
    uint8_t buf[HIL_SERIAL_MAX_ENCODED];
    uint8_t len;
    uint8_t hunting; /* discarding an oversize run up to the next 0x00 */
    uint32_t frames;
    uint32_t crc_errors;
    uint32_t cobs_errors;
    uint32_t oversize;
    uint32_t malformed;
    uint32_t bytes_dropped;
} hil_deframer_t;

void hil_deframer_init(hil_deframer_t *d);
/* Forget a partial frame (e.g. after the port was reopened); keeps the counters. */
void hil_deframer_reset(hil_deframer_t *d);
/* Push one received byte. Returns 1 when it completed a valid frame (then in
 * `out`), 0 otherwise; bad segments are counted and dropped, never reported. */
int hil_deframer_push(hil_deframer_t *d, uint8_t byte, hil_frame_t *out);

#ifdef __cplusplus
}
#endif

#endif /* HIL_PROTOCOL_H */
