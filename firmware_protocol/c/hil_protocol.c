/*
 * hil_protocol.c - frame codec, COBS and CRC-16 of the motion card protocol.
 * See hil_protocol.h; PROTOCOL.md is normative.
 */
#include "hil_protocol.h"

/* --- little-endian field access ------------------------------------------ */

static uint16_t get_u16(const uint8_t *p) { return (uint16_t)(p[0] | (uint16_t)(p[1] << 8)); }

static uint32_t get_u32(const uint8_t *p)
{
    return (uint32_t)p[0] | ((uint32_t)p[1] << 8) | ((uint32_t)p[2] << 16) | ((uint32_t)p[3] << 24);
}

/* Two's complement without implementation-defined conversion of a large
 * unsigned value to int32_t. */
static int32_t get_i32(const uint8_t *p)
{
    uint32_t u = get_u32(p);
    if (u <= 0x7FFFFFFFul) {
        return (int32_t)u;
    }
    return (int32_t)(u - 0x80000000ul) - (int32_t)0x7FFFFFFFl - 1;
}

static void put_u16(uint8_t *p, uint16_t v)
{
    p[0] = (uint8_t)(v & 0xFFu);
    p[1] = (uint8_t)(v >> 8);
}

static void put_u32(uint8_t *p, uint32_t v)
{
    p[0] = (uint8_t)(v & 0xFFu);
    p[1] = (uint8_t)((v >> 8) & 0xFFu);
    p[2] = (uint8_t)((v >> 16) & 0xFFu);
    p[3] = (uint8_t)(v >> 24);
}

static void put_i32(uint8_t *p, int32_t v) { put_u32(p, (uint32_t)v); }

/* --- codec ---------------------------------------------------------------- */

int hil_dlc_of(uint8_t function)
{
    switch (function) {
    case HIL_FN_ESTOP: return HIL_DLC_ESTOP;
    case HIL_FN_SYNC: return HIL_DLC_SYNC;
    case HIL_FN_FAULT_EVENT: return HIL_DLC_FAULT_EVENT;
    case HIL_FN_AXIS_FEEDBACK_0:
    case HIL_FN_AXIS_FEEDBACK_1:
    case HIL_FN_AXIS_FEEDBACK_2:
    case HIL_FN_AXIS_FEEDBACK_3: return HIL_DLC_AXIS_FEEDBACK;
    case HIL_FN_FEEDBACK_TIME: return HIL_DLC_FEEDBACK_TIME;
    case HIL_FN_COMMAND: return HIL_DLC_COMMAND;
    case HIL_FN_HELLO: return HIL_DLC_HELLO;
    case HIL_FN_HELLO_REPLY: return HIL_DLC_HELLO_REPLY;
    case HIL_FN_AXIS_ENABLE: return HIL_DLC_AXIS_ENABLE;
    case HIL_FN_CLEAR_FAULT: return HIL_DLC_CLEAR_FAULT;
    case HIL_FN_SET_WATCHDOG: return HIL_DLC_SET_WATCHDOG;
    case HIL_FN_ACK: return HIL_DLC_ACK;
    case HIL_FN_HOMING: return HIL_DLC_HOMING;
    case HIL_FN_HOST_HEARTBEAT: return HIL_DLC_HOST_HEARTBEAT;
    case HIL_FN_CARD_HEARTBEAT: return HIL_DLC_CARD_HEARTBEAT;
    default: return -1;
    }
}

/* The range checks of firmware_protocol.codec, shared by encode and decode. */
static bool axis_ok(uint8_t axis) { return axis < HIL_AXIS_COUNT; }
static bool mask_ok(uint8_t mask) { return (mask & (uint8_t)~HIL_AXIS_MASK_ALL) == 0u; }
static bool fault_ok(uint8_t fault) { return fault <= HIL_FAULT_MAX; }
static bool state_ok(uint8_t state) { return state <= HIL_STATE_MAX; }
static bool status_ok(uint8_t status) { return (status & HIL_STATUS_RESERVED_MASK) == 0u; }
static bool watchdog_ok(uint16_t ms) { return ms >= HIL_WATCHDOG_MIN_MS && ms <= HIL_WATCHDOG_MAX_MS; }

static bool fields_ok(uint8_t function, const hil_msg_t *m)
{
    switch (function) {
    case HIL_FN_FAULT_EVENT:
        return axis_ok(m->u.fault_event.axis) && fault_ok(m->u.fault_event.fault);
    case HIL_FN_AXIS_FEEDBACK_0:
        return axis_ok(m->u.axis_feedback.axis) && status_ok(m->u.axis_feedback.status) &&
               fault_ok(m->u.axis_feedback.fault);
    case HIL_FN_FEEDBACK_TIME: return state_ok(m->u.feedback_time.state);
    case HIL_FN_COMMAND: return axis_ok(m->u.command.axis) && m->u.command.mode <= HIL_MODE_MAX;
    case HIL_FN_AXIS_ENABLE:
        return mask_ok(m->u.axis_enable.axis_mask) && m->u.axis_enable.enable <= 1u;
    case HIL_FN_CLEAR_FAULT: return mask_ok(m->u.clear_fault.axis_mask);
    case HIL_FN_HOMING: return mask_ok(m->u.homing.axis_mask) && m->u.homing.on <= 1u;
    case HIL_FN_SET_WATCHDOG: return watchdog_ok(m->u.set_watchdog.timeout_ms);
    case HIL_FN_ACK: return m->u.ack.function <= HIL_FUNCTION_MAX && m->u.ack.result <= HIL_ACK_MAX;
    case HIL_FN_CARD_HEARTBEAT:
        return state_ok(m->u.card_heartbeat.state) && mask_ok(m->u.card_heartbeat.fault_mask);
    default: return true; /* every value of every field is valid */
    }
}

/* AxisFeedback 0x10..0x13 share one layout. */
static uint8_t layout_of(uint8_t function)
{
    if (function >= HIL_FN_AXIS_FEEDBACK_0 && function <= HIL_FN_AXIS_FEEDBACK_3) {
        return HIL_FN_AXIS_FEEDBACK_0;
    }
    return function;
}

int hil_encode(const hil_msg_t *msg, hil_frame_t *out)
{
    uint8_t d[HIL_MAX_DLC] = {0};
    uint8_t function;
    uint8_t layout;
    int dlc;
    uint8_t i;

    if (msg == NULL || out == NULL) {
        return HIL_ERR_ARG;
    }
    if (msg->node_id < HIL_NODE_ID_MIN || msg->node_id > HIL_NODE_ID_MAX) {
        return HIL_ERR_NODE;
    }
    function = msg->function;
    dlc = hil_dlc_of(function);
    if (dlc < 0) {
        return HIL_ERR_FUNCTION;
    }
    layout = layout_of(function);
    if (!fields_ok(layout, msg)) {
        return HIL_ERR_RANGE;
    }
    switch (layout) {
    case HIL_FN_ESTOP: d[0] = msg->u.estop.reason; break;
    case HIL_FN_SYNC: put_u16(d, msg->u.sync.seq); break;
    case HIL_FN_FAULT_EVENT:
        d[0] = msg->u.fault_event.axis;
        d[1] = msg->u.fault_event.fault;
        put_u32(d + 2, msg->u.fault_event.card_time_us);
        break;
    case HIL_FN_AXIS_FEEDBACK_0:
        function = (uint8_t)(HIL_FN_AXIS_FEEDBACK_0 + msg->u.axis_feedback.axis);
        put_i32(d, msg->u.axis_feedback.count);
        put_u16(d + 4, msg->u.axis_feedback.seq);
        d[6] = msg->u.axis_feedback.status;
        d[7] = msg->u.axis_feedback.fault;
        break;
    case HIL_FN_FEEDBACK_TIME:
        put_u16(d, msg->u.feedback_time.seq);
        put_u32(d + 2, msg->u.feedback_time.card_time_us);
        d[6] = msg->u.feedback_time.boot_counter;
        d[7] = msg->u.feedback_time.state;
        break;
    case HIL_FN_COMMAND:
        put_u16(d, msg->u.command.seq);
        d[2] = msg->u.command.axis;
        d[3] = msg->u.command.mode;
        put_i32(d + 4, msg->u.command.setpoint_micro);
        break;
    case HIL_FN_HELLO:
        d[0] = msg->u.hello.proto_major;
        d[1] = msg->u.hello.proto_minor;
        break;
    case HIL_FN_HELLO_REPLY:
        d[0] = msg->u.hello_reply.proto_major;
        d[1] = msg->u.hello_reply.proto_minor;
        d[2] = msg->u.hello_reply.fw_major;
        d[3] = msg->u.hello_reply.fw_minor;
        d[4] = msg->u.hello_reply.fw_patch;
        d[5] = msg->u.hello_reply.axis_count;
        d[6] = msg->u.hello_reply.boot_counter;
        break;
    case HIL_FN_AXIS_ENABLE:
        d[0] = msg->u.axis_enable.axis_mask;
        d[1] = msg->u.axis_enable.enable;
        break;
    case HIL_FN_CLEAR_FAULT: d[0] = msg->u.clear_fault.axis_mask; break;
    case HIL_FN_HOMING:
        d[0] = msg->u.homing.axis_mask;
        d[1] = msg->u.homing.on;
        break;
    case HIL_FN_SET_WATCHDOG: put_u16(d, msg->u.set_watchdog.timeout_ms); break;
    case HIL_FN_ACK:
        d[0] = msg->u.ack.function;
        d[1] = msg->u.ack.result;
        put_u16(d + 2, msg->u.ack.detail);
        break;
    case HIL_FN_HOST_HEARTBEAT: d[0] = msg->u.host_heartbeat.counter; break;
    case HIL_FN_CARD_HEARTBEAT:
        d[0] = msg->u.card_heartbeat.counter;
        d[1] = msg->u.card_heartbeat.state;
        d[2] = msg->u.card_heartbeat.fault_mask;
        d[3] = msg->u.card_heartbeat.boot_counter;
        break;
    default: return HIL_ERR_FUNCTION; /* unreachable: hil_dlc_of knows the same set */
    }
    out->id = HIL_CAN_ID(function, msg->node_id);
    out->dlc = (uint8_t)dlc;
    for (i = 0; i < HIL_MAX_DLC; i++) {
        out->data[i] = i < out->dlc ? d[i] : 0u;
    }
    return HIL_OK;
}

int hil_decode(const hil_frame_t *frame, hil_msg_t *out)
{
    hil_msg_t m;
    const uint8_t *d;
    uint8_t function;
    uint8_t layout;
    int dlc;

    if (frame == NULL || out == NULL) {
        return HIL_ERR_ARG;
    }
    if (frame->id > HIL_MAX_ARBITRATION_ID) {
        return HIL_ERR_ID;
    }
    if (HIL_NODE_OF(frame->id) == 0u) {
        return HIL_ERR_NODE;
    }
    function = HIL_FUNCTION_OF(frame->id);
    dlc = hil_dlc_of(function);
    if (dlc < 0) {
        return HIL_ERR_FUNCTION;
    }
    if (frame->dlc != (uint8_t)dlc) {
        return HIL_ERR_LENGTH;
    }
    d = frame->data;
    m.function = function;
    m.node_id = HIL_NODE_OF(frame->id);
    layout = layout_of(function);
    switch (layout) {
    case HIL_FN_ESTOP: m.u.estop.reason = d[0]; break;
    case HIL_FN_SYNC: m.u.sync.seq = get_u16(d); break;
    case HIL_FN_FAULT_EVENT:
        m.u.fault_event.axis = d[0];
        m.u.fault_event.fault = d[1];
        m.u.fault_event.card_time_us = get_u32(d + 2);
        break;
    case HIL_FN_AXIS_FEEDBACK_0:
        m.u.axis_feedback.axis = (uint8_t)(function - HIL_FN_AXIS_FEEDBACK_0);
        m.u.axis_feedback.count = get_i32(d);
        m.u.axis_feedback.seq = get_u16(d + 4);
        m.u.axis_feedback.status = d[6];
        m.u.axis_feedback.fault = d[7];
        break;
    case HIL_FN_FEEDBACK_TIME:
        m.u.feedback_time.seq = get_u16(d);
        m.u.feedback_time.card_time_us = get_u32(d + 2);
        m.u.feedback_time.boot_counter = d[6];
        m.u.feedback_time.state = d[7];
        break;
    case HIL_FN_COMMAND:
        m.u.command.seq = get_u16(d);
        m.u.command.axis = d[2];
        m.u.command.mode = d[3];
        m.u.command.setpoint_micro = get_i32(d + 4);
        break;
    case HIL_FN_HELLO:
        m.u.hello.proto_major = d[0];
        m.u.hello.proto_minor = d[1];
        break;
    case HIL_FN_HELLO_REPLY:
        m.u.hello_reply.proto_major = d[0];
        m.u.hello_reply.proto_minor = d[1];
        m.u.hello_reply.fw_major = d[2];
        m.u.hello_reply.fw_minor = d[3];
        m.u.hello_reply.fw_patch = d[4];
        m.u.hello_reply.axis_count = d[5];
        m.u.hello_reply.boot_counter = d[6];
        break;
    case HIL_FN_AXIS_ENABLE:
        m.u.axis_enable.axis_mask = d[0];
        m.u.axis_enable.enable = d[1];
        break;
    case HIL_FN_CLEAR_FAULT: m.u.clear_fault.axis_mask = d[0]; break;
    case HIL_FN_HOMING:
        m.u.homing.axis_mask = d[0];
        m.u.homing.on = d[1];
        break;
    case HIL_FN_SET_WATCHDOG: m.u.set_watchdog.timeout_ms = get_u16(d); break;
    case HIL_FN_ACK:
        m.u.ack.function = d[0];
        m.u.ack.result = d[1];
        m.u.ack.detail = get_u16(d + 2);
        break;
    case HIL_FN_HOST_HEARTBEAT: m.u.host_heartbeat.counter = d[0]; break;
    case HIL_FN_CARD_HEARTBEAT:
        m.u.card_heartbeat.counter = d[0];
        m.u.card_heartbeat.state = d[1];
        m.u.card_heartbeat.fault_mask = d[2];
        m.u.card_heartbeat.boot_counter = d[3];
        break;
    default: return HIL_ERR_FUNCTION;
    }
    if (!fields_ok(layout, &m)) {
        return HIL_ERR_RANGE;
    }
    *out = m;
    return HIL_OK;
}

/* --- CRC-16/CCITT-FALSE (§9.3) -------------------------------------------- */

/* 256 entries of poly 0x1021, MSB first: crc = (crc << 8) ^ T[(crc >> 8) ^ byte].
 * 512 bytes of flash. The Python side is binascii.crc_hqx(data, 0xFFFF); the two agree
 * (tests/firmware_protocol/test_c_codec.py, test_serial_framing.py). */
static const uint16_t crc_table[256] = {
    0x0000, 0x1021, 0x2042, 0x3063, 0x4084, 0x50A5, 0x60C6, 0x70E7, 0x8108, 0x9129, 0xA14A,
    0xB16B, 0xC18C, 0xD1AD, 0xE1CE, 0xF1EF, 0x1231, 0x0210, 0x3273, 0x2252, 0x52B5, 0x4294,
    0x72F7, 0x62D6, 0x9339, 0x8318, 0xB37B, 0xA35A, 0xD3BD, 0xC39C, 0xF3FF, 0xE3DE, 0x2462,
    0x3443, 0x0420, 0x1401, 0x64E6, 0x74C7, 0x44A4, 0x5485, 0xA56A, 0xB54B, 0x8528, 0x9509,
    0xE5EE, 0xF5CF, 0xC5AC, 0xD58D, 0x3653, 0x2672, 0x1611, 0x0630, 0x76D7, 0x66F6, 0x5695,
    0x46B4, 0xB75B, 0xA77A, 0x9719, 0x8738, 0xF7DF, 0xE7FE, 0xD79D, 0xC7BC, 0x48C4, 0x58E5,
    0x6886, 0x78A7, 0x0840, 0x1861, 0x2802, 0x3823, 0xC9CC, 0xD9ED, 0xE98E, 0xF9AF, 0x8948,
    0x9969, 0xA90A, 0xB92B, 0x5AF5, 0x4AD4, 0x7AB7, 0x6A96, 0x1A71, 0x0A50, 0x3A33, 0x2A12,
    0xDBFD, 0xCBDC, 0xFBBF, 0xEB9E, 0x9B79, 0x8B58, 0xBB3B, 0xAB1A, 0x6CA6, 0x7C87, 0x4CE4,
    0x5CC5, 0x2C22, 0x3C03, 0x0C60, 0x1C41, 0xEDAE, 0xFD8F, 0xCDEC, 0xDDCD, 0xAD2A, 0xBD0B,
    0x8D68, 0x9D49, 0x7E97, 0x6EB6, 0x5ED5, 0x4EF4, 0x3E13, 0x2E32, 0x1E51, 0x0E70, 0xFF9F,
    0xEFBE, 0xDFDD, 0xCFFC, 0xBF1B, 0xAF3A, 0x9F59, 0x8F78, 0x9188, 0x81A9, 0xB1CA, 0xA1EB,
    0xD10C, 0xC12D, 0xF14E, 0xE16F, 0x1080, 0x00A1, 0x30C2, 0x20E3, 0x5004, 0x4025, 0x7046,
    0x6067, 0x83B9, 0x9398, 0xA3FB, 0xB3DA, 0xC33D, 0xD31C, 0xE37F, 0xF35E, 0x02B1, 0x1290,
    0x22F3, 0x32D2, 0x4235, 0x5214, 0x6277, 0x7256, 0xB5EA, 0xA5CB, 0x95A8, 0x8589, 0xF56E,
    0xE54F, 0xD52C, 0xC50D, 0x34E2, 0x24C3, 0x14A0, 0x0481, 0x7466, 0x6447, 0x5424, 0x4405,
    0xA7DB, 0xB7FA, 0x8799, 0x97B8, 0xE75F, 0xF77E, 0xC71D, 0xD73C, 0x26D3, 0x36F2, 0x0691,
    0x16B0, 0x6657, 0x7676, 0x4615, 0x5634, 0xD94C, 0xC96D, 0xF90E, 0xE92F, 0x99C8, 0x89E9,
    0xB98A, 0xA9AB, 0x5844, 0x4865, 0x7806, 0x6827, 0x18C0, 0x08E1, 0x3882, 0x28A3, 0xCB7D,
    0xDB5C, 0xEB3F, 0xFB1E, 0x8BF9, 0x9BD8, 0xABBB, 0xBB9A, 0x4A75, 0x5A54, 0x6A37, 0x7A16,
    0x0AF1, 0x1AD0, 0x2AB3, 0x3A92, 0xFD2E, 0xED0F, 0xDD6C, 0xCD4D, 0xBDAA, 0xAD8B, 0x9DE8,
    0x8DC9, 0x7C26, 0x6C07, 0x5C64, 0x4C45, 0x3CA2, 0x2C83, 0x1CE0, 0x0CC1, 0xEF1F, 0xFF3E,
    0xCF5D, 0xDF7C, 0xAF9B, 0xBFBA, 0x8FD9, 0x9FF8, 0x6E17, 0x7E36, 0x4E55, 0x5E74, 0x2E93,
    0x3EB2, 0x0ED1, 0x1EF0,
};

uint16_t hil_crc16(const uint8_t *data, size_t len, uint16_t crc)
{
    size_t i;
    if (data == NULL) {
        return crc;
    }
    for (i = 0; i < len; i++) {
        crc = (uint16_t)((uint16_t)(crc << 8) ^ crc_table[((unsigned)(crc >> 8) ^ data[i]) & 0xFFu]);
    }
    return crc;
}

/* --- COBS and the serial frame (§9.2, §9.5) -------------------------------- */

size_t hil_serial_encode(const hil_frame_t *frame, uint8_t out[HIL_SERIAL_MAX_WIRE])
{
    uint8_t raw[HIL_SERIAL_MAX_RAW];
    size_t n;
    size_t i;
    size_t code_at;
    size_t o;
    uint16_t crc;

    if (frame == NULL || out == NULL || frame->id > HIL_MAX_ARBITRATION_ID ||
        frame->dlc > HIL_MAX_DLC) {
        return 0u;
    }
    raw[0] = (uint8_t)(frame->id & 0xFFu);
    raw[1] = (uint8_t)(frame->id >> 8);
    raw[2] = frame->dlc;
    for (i = 0; i < frame->dlc; i++) {
        raw[3u + i] = frame->data[i];
    }
    n = 3u + frame->dlc;
    crc = hil_crc16(raw, n, HIL_CRC16_INIT);
    raw[n] = (uint8_t)(crc & 0xFFu);
    raw[n + 1u] = (uint8_t)(crc >> 8);
    n += 2u;
    /* A frame is shorter than 254 bytes: each zero-free run becomes
     * (run length + 1, run), and no code byte reaches 0xFF. */
    code_at = 0u;
    o = 1u;
    for (i = 0; i < n; i++) {
        if (raw[i] == 0u) {
            out[code_at] = (uint8_t)(o - code_at);
            code_at = o++;
        } else {
            out[o++] = raw[i];
        }
    }
    out[code_at] = (uint8_t)(o - code_at);
    out[o++] = HIL_SERIAL_DELIMITER;
    return o;
}

int hil_serial_decode(const uint8_t *segment, size_t len, hil_frame_t *out)
{
    uint8_t raw[HIL_SERIAL_MAX_ENCODED];
    size_t i = 0u;
    size_t n = 0u;
    size_t k;
    uint16_t crc;
    uint16_t got;
    uint16_t id;
    uint8_t dlc;

    if (segment == NULL || out == NULL) {
        return HIL_ERR_ARG;
    }
    if (len > HIL_SERIAL_MAX_ENCODED) {
        return HIL_SERIAL_OVERSIZE;
    }
    while (i < len) {
        size_t code = segment[i];
        size_t end = i + code;
        if (code == 0u || end > len) {
            return HIL_SERIAL_COBS; /* a 0x00 inside, or a code pointing past the end */
        }
        for (k = i + 1u; k < end; k++) {
            if (segment[k] == 0u) {
                return HIL_SERIAL_COBS;
            }
            raw[n++] = segment[k];
        }
        i = end;
        if (code != 0xFFu && i < len) {
            raw[n++] = 0u;
        }
    }
    if (n < HIL_SERIAL_MIN_RAW) {
        return HIL_SERIAL_MALFORMED;
    }
    crc = hil_crc16(raw, n - 2u, HIL_CRC16_INIT);
    got = (uint16_t)(raw[n - 2u] | (uint16_t)(raw[n - 1u] << 8));
    if (crc != got) {
        return HIL_SERIAL_CRC;
    }
    dlc = raw[2];
    id = (uint16_t)(raw[0] | (uint16_t)(raw[1] << 8));
    if (n != HIL_SERIAL_MIN_RAW + dlc || id > HIL_MAX_ARBITRATION_ID) {
        return HIL_SERIAL_MALFORMED;
    }
    out->id = id;
    out->dlc = dlc;
    for (k = 0; k < HIL_MAX_DLC; k++) {
        out->data[k] = k < dlc ? raw[3u + k] : 0u;
    }
    return HIL_OK;
}

void hil_deframer_init(hil_deframer_t *d)
{
    size_t i;
    if (d == NULL) {
        return;
    }
    for (i = 0; i < HIL_SERIAL_MAX_ENCODED; i++) {
        d->buf[i] = 0u;
    }
    d->len = 0u;
    d->hunting = 0u;
    d->frames = 0u;
    d->crc_errors = 0u;
    d->cobs_errors = 0u;
    d->oversize = 0u;
    d->malformed = 0u;
    d->bytes_dropped = 0u;
}

void hil_deframer_reset(hil_deframer_t *d)
{
    if (d != NULL) {
        d->len = 0u;
        d->hunting = 0u;
    }
}

int hil_deframer_push(hil_deframer_t *d, uint8_t byte, hil_frame_t *out)
{
    int rc;
    if (d == NULL || out == NULL) {
        return 0;
    }
    if (byte != HIL_SERIAL_DELIMITER) {
        if (d->hunting) {
            d->bytes_dropped++;
        } else if (d->len < HIL_SERIAL_MAX_ENCODED) {
            d->buf[d->len++] = byte;
        } else {
            /* A run without delimiter outgrew the buffer: counted once as
             * oversize and discarded up to the next 0x00 (§9.5). */
            d->oversize++;
            d->bytes_dropped += (uint32_t)d->len + 1u;
            d->len = 0u;
            d->hunting = 1u;
        }
        return 0;
    }
    if (d->hunting) {
        d->hunting = 0u;
        return 0;
    }
    if (d->len == 0u) {
        return 0; /* idle fill */
    }
    rc = hil_serial_decode(d->buf, d->len, out);
    if (rc == HIL_OK) {
        d->frames++;
        d->len = 0u;
        return 1;
    }
    switch (rc) {
    case HIL_SERIAL_CRC: d->crc_errors++; break;
    case HIL_SERIAL_COBS: d->cobs_errors++; break;
    case HIL_SERIAL_OVERSIZE: d->oversize++; break;
    default: d->malformed++; break;
    }
    d->bytes_dropped += d->len;
    d->len = 0u;
    return 0;
}
