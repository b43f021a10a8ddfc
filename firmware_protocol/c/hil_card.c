/*
 * hil_card.c - the motion card's state machine (see hil_card.h).
 *
 * Rules where PROTOCOL.md leaves room are those of sim_backend/firmware.py:
 * a malformed AxisEnable/ClearFault/SetWatchdog/EStop for this node is
 * answered Ack(fn, BAD_ARGUMENT, 0), an unknown function Ack(fn, REJECTED,
 * 0); card-to-host frames with this node id are ignored (never answered);
 * limit switches latch only while the drive is enabled; EStop overwrites a
 * latched fault; ClearFault of a limit fault while that switch is still
 * pressed is refused (the axis' own switch); enabling an axis without a
 * drive is REJECTED with detail = those axes. Homing mode (§6.9): the mode
 * only on axes with a drive; an ACCELERATION Command applied as VELOCITY 0.
 */
#include "hil_card.h"

#define ALL_AXES HIL_AXIS_MASK_ALL

/* now has reached deadline (both on the wrapping u32 clock, less than 2^31 us apart). */
static bool reached(uint32_t now, uint32_t deadline) { return (uint32_t)(now - deadline) < 0x80000000ul; }

static uint32_t now_us(const hil_card_t *c) { return c->hal.now_us(c->hal.ctx); }

static uint8_t bit(uint8_t axis) { return (uint8_t)(1u << axis); }

static void emit(hil_card_t *c, const hil_event_t *ev)
{
    if (c->hal.event != NULL) {
        c->hal.event(c->hal.ctx, ev);
    }
}

static void event_mask(hil_card_t *c, uint8_t kind, uint8_t mask)
{
    hil_event_t ev = {0};
    ev.kind = kind;
    ev.mask = mask;
    ev.time_us = now_us(c);
    emit(c, &ev);
}

static void transmit(hil_card_t *c, hil_msg_t *m)
{
    hil_frame_t f;
    m->node_id = c->cfg.node_id;
    if (hil_encode(m, &f) != HIL_OK) {
        return; /* unreachable: the card only builds valid messages */
    }
    if (!c->hal.send(c->hal.ctx, &f)) {
        hil_event_t ev = {0};
        c->stats.tx_failed++;
        ev.kind = HIL_EVENT_TX_FAILED;
        ev.can_id = f.id;
        ev.time_us = now_us(c);
        emit(c, &ev);
    }
}

static void ack(hil_card_t *c, uint8_t function, uint8_t result, uint16_t detail)
{
    hil_msg_t m;
    m.function = HIL_FN_ACK;
    m.u.ack.function = function;
    m.u.ack.result = result;
    m.u.ack.detail = detail;
    transmit(c, &m);
}

/* Disable the drives in mask that are enabled, before anything is reported. */
static void disable(hil_card_t *c, uint8_t mask)
{
    uint8_t axis;
    mask &= c->enabled;
    for (axis = 0; axis < HIL_AXIS_COUNT; axis++) {
        if (mask & bit(axis)) {
            c->enabled = (uint8_t)(c->enabled & ~bit(axis));
            c->hal.drive_enable(c->hal.ctx, axis, false);
        }
    }
}

static void latch(hil_card_t *c, uint8_t axis, uint8_t code, uint8_t cause, uint8_t reason)
{
    hil_msg_t m;
    hil_event_t ev = {0};
    uint32_t t = now_us(c);
    c->faults[axis] = code;
    c->stats.faults_latched++;
    m.function = HIL_FN_FAULT_EVENT;
    m.u.fault_event.axis = axis;
    m.u.fault_event.fault = code;
    m.u.fault_event.card_time_us = t;
    transmit(c, &m);
    ev.kind = HIL_EVENT_FAULT;
    ev.axis = axis;
    ev.code = code;
    ev.cause = cause;
    ev.reason = reason;
    ev.time_us = t;
    emit(c, &ev);
}

/* The switch of a limit fault: LIMIT_MIN -> HIL_LIMIT_MIN(axis), ...; 0 for others. */
static uint8_t switch_of(uint8_t axis, uint8_t fault)
{
    if (fault == HIL_FAULT_LIMIT_MIN) {
        return HIL_LIMIT_MIN(axis);
    }
    if (fault == HIL_FAULT_LIMIT_MAX) {
        return HIL_LIMIT_MAX(axis);
    }
    return 0u;
}

/* Homing mode (§6.9): the axis sits on the switch of its latched limit fault. */
static bool backing_off(const hil_card_t *c, uint8_t axis, uint8_t limits)
{
    uint8_t sw = switch_of(axis, c->faults[axis]);
    return (c->homing & bit(axis)) != 0u && sw != 0u && (limits & sw) != 0u;
}

/* Homing mode: the setpoint the drive gets (clamped speed, never towards the switch
 * it backs off). */
static void homing_setpoint(const hil_card_t *c, uint8_t axis, uint8_t *mode, int32_t *sp)
{
    uint8_t fault = c->faults[axis];
    if (*mode != HIL_MODE_VELOCITY) {
        *mode = HIL_MODE_VELOCITY;
        *sp = 0;
    }
    if (*sp > HIL_HOMING_SPEED_MAX_MICRO) {
        *sp = HIL_HOMING_SPEED_MAX_MICRO;
    } else if (*sp < -HIL_HOMING_SPEED_MAX_MICRO) {
        *sp = -HIL_HOMING_SPEED_MAX_MICRO;
    }
    if ((fault == HIL_FAULT_LIMIT_MIN && *sp < 0) || (fault == HIL_FAULT_LIMIT_MAX && *sp > 0)) {
        *sp = 0;
    }
}

/* Homing mode: release the limit faults whose switch is open (§6.9). */
static void release_open_switches(hil_card_t *c, uint8_t limits)
{
    uint8_t released = 0u;
    uint8_t axis;
    for (axis = 0; axis < HIL_AXIS_COUNT; axis++) {
        uint8_t sw = switch_of(axis, c->faults[axis]);
        if ((c->homing & bit(axis)) && sw != 0u && !(limits & sw)) {
            c->faults[axis] = HIL_FAULT_NONE;
            released |= bit(axis);
        }
    }
    if (released) {
        event_mask(c, HIL_EVENT_RELEASE, released);
    }
}

static void feed_watchdog(hil_card_t *c) { c->wd_deadline_us = now_us(c) + (uint32_t)c->watchdog_ms * 1000u; }

static uint8_t status_of_fault(uint8_t fault)
{
    switch (fault) {
    case HIL_FAULT_NONE: return 0u;
    case HIL_FAULT_WATCHDOG: return HIL_STATUS_WATCHDOG | HIL_STATUS_FAULT;
    case HIL_FAULT_ESTOP: return HIL_STATUS_ESTOP | HIL_STATUS_FAULT;
    default: return HIL_STATUS_FAULT;
    }
}

/* --- public --------------------------------------------------------------- */

void hil_card_default_config(hil_card_config_t *cfg)
{
    if (cfg == NULL) {
        return;
    }
    cfg->node_id = 1u;
    cfg->boot_counter = 1u;
    cfg->drive_mask = 0x01u;
    cfg->fw_major = HIL_FW_VERSION_MAJOR;
    cfg->fw_minor = HIL_FW_VERSION_MINOR;
    cfg->fw_patch = HIL_FW_VERSION_PATCH;
    cfg->proto_major = HIL_PROTO_MAJOR;
    cfg->proto_minor = HIL_PROTO_MINOR;
    cfg->watchdog_ms = HIL_WATCHDOG_DEFAULT_MS;
}

int hil_card_init(hil_card_t *card, const hil_hal_t *hal, const hil_card_config_t *cfg)
{
    uint8_t axis;
    if (card == NULL || hal == NULL || cfg == NULL || hal->now_us == NULL ||
        hal->latch_encoders == NULL || hal->read_limits == NULL || hal->drive_enable == NULL ||
        hal->drive_setpoint == NULL || hal->send == NULL) {
        return HIL_ERR_ARG;
    }
    if (cfg->node_id < HIL_NODE_ID_MIN || cfg->node_id > HIL_NODE_ID_MAX) {
        return HIL_ERR_NODE;
    }
    if (cfg->watchdog_ms < HIL_WATCHDOG_MIN_MS || cfg->watchdog_ms > HIL_WATCHDOG_MAX_MS ||
        (cfg->drive_mask & (uint8_t)~ALL_AXES) != 0u) {
        return HIL_ERR_RANGE;
    }
    card->hal = *hal;
    card->cfg = *cfg;
    card->booting = 1u;
    card->enabled = 0u;
    card->homing = 0u;
    for (axis = 0; axis < HIL_AXIS_COUNT; axis++) {
        card->faults[axis] = HIL_FAULT_NONE;
        /* Whatever the hardware did before the reset: drives off, setpoint zero. */
        if (cfg->drive_mask & bit(axis)) {
            card->hal.drive_enable(card->hal.ctx, axis, false);
            card->hal.drive_setpoint(card->hal.ctx, axis, HIL_MODE_ACCELERATION, 0);
        }
    }
    card->hb_counter = 0u;
    card->host_hb_counter = 0u;
    card->host_hb_seen = 0u;
    card->watchdog_ms = cfg->watchdog_ms;
    card->wd_deadline_us = 0u;
    card->next_hb_us = now_us(card) + HIL_HEARTBEAT_PERIOD_US;
    card->stats.frames_rx = 0u;
    card->stats.malformed = 0u;
    card->stats.foreign = 0u;
    card->stats.ignored_frames = 0u;
    card->stats.ignored_commands = 0u;
    card->stats.syncs = 0u;
    card->stats.commands = 0u;
    card->stats.faults_latched = 0u;
    card->stats.tx_failed = 0u;
    return HIL_OK;
}

void hil_card_start(hil_card_t *card)
{
    if (card != NULL) {
        card->booting = 0u;
    }
}

uint8_t hil_card_fault_mask(const hil_card_t *card)
{
    uint8_t mask = 0u;
    uint8_t axis;
    for (axis = 0; axis < HIL_AXIS_COUNT; axis++) {
        if (card->faults[axis] != HIL_FAULT_NONE) {
            mask |= bit(axis);
        }
    }
    return mask;
}

uint8_t hil_card_state(const hil_card_t *card)
{
    if (card->booting) {
        return HIL_STATE_BOOT;
    }
    if (hil_card_fault_mask(card) != 0u) {
        return HIL_STATE_FAULT;
    }
    return card->enabled ? HIL_STATE_RUNNING : HIL_STATE_READY;
}

uint8_t hil_card_enabled_mask(const hil_card_t *card) { return card->enabled; }

uint8_t hil_card_homing_mask(const hil_card_t *card) { return card->homing; }

uint8_t hil_card_fault_of(const hil_card_t *card, uint8_t axis)
{
    return axis < HIL_AXIS_COUNT ? card->faults[axis] : HIL_FAULT_NONE;
}

uint16_t hil_card_watchdog_ms(const hil_card_t *card) { return card->watchdog_ms; }

int hil_card_last_host_heartbeat(const hil_card_t *card)
{
    return card->host_hb_seen ? (int)card->host_hb_counter : -1;
}

void hil_card_get_stats(const hil_card_t *card, hil_card_stats_t *out)
{
    if (card != NULL && out != NULL) {
        *out = card->stats;
    }
}

size_t hil_card_sizeof(void) { return sizeof(hil_card_t); }

/* --- requests ------------------------------------------------------------- */

static void on_sync(hil_card_t *c, uint16_t seq)
{
    int32_t counts[HIL_AXIS_COUNT] = {0, 0, 0, 0};
    hil_msg_t m;
    uint32_t t;
    uint8_t limits;
    uint8_t axis;

    c->stats.syncs++;
    /* One latch for all four axes, at the same instant (§5). */
    t = now_us(c);
    c->hal.latch_encoders(c->hal.ctx, counts);
    limits = c->hal.read_limits(c->hal.ctx);
    for (axis = 0; axis < HIL_AXIS_COUNT; axis++) {
        uint8_t status = status_of_fault(c->faults[axis]);
        if (c->enabled & bit(axis)) {
            status |= HIL_STATUS_ENABLED;
        }
        if (limits & HIL_LIMIT_MIN(axis)) {
            status |= HIL_STATUS_LIMIT_MIN;
        }
        if (limits & HIL_LIMIT_MAX(axis)) {
            status |= HIL_STATUS_LIMIT_MAX;
        }
        m.function = (uint8_t)(HIL_FN_AXIS_FEEDBACK_0 + axis);
        m.u.axis_feedback.axis = axis;
        m.u.axis_feedback.count = counts[axis];
        m.u.axis_feedback.seq = seq;
        m.u.axis_feedback.status = status;
        m.u.axis_feedback.fault = c->faults[axis];
        transmit(c, &m);
    }
    m.function = HIL_FN_FEEDBACK_TIME;
    m.u.feedback_time.seq = seq;
    m.u.feedback_time.card_time_us = t;
    m.u.feedback_time.boot_counter = c->cfg.boot_counter;
    m.u.feedback_time.state = hil_card_state(c);
    transmit(c, &m);
}

static void on_command(hil_card_t *c, const hil_command_t *cmd)
{
    c->stats.commands++;
    /* Any Command feeds the watchdog (§6.6), applied or not. */
    feed_watchdog(c);
    if (!(c->cfg.drive_mask & c->enabled & bit(cmd->axis))) {
        c->stats.ignored_commands++;
        return;
    }
    if (c->homing & bit(cmd->axis)) {
        uint8_t mode = cmd->mode;
        int32_t sp = cmd->setpoint_micro;
        homing_setpoint(c, cmd->axis, &mode, &sp);
        c->hal.drive_setpoint(c->hal.ctx, cmd->axis, mode, sp);
        return;
    }
    c->hal.drive_setpoint(c->hal.ctx, cmd->axis, cmd->mode, cmd->setpoint_micro);
}

static void on_hello(hil_card_t *c)
{
    hil_msg_t m;
    m.function = HIL_FN_HELLO_REPLY;
    m.u.hello_reply.proto_major = c->cfg.proto_major;
    m.u.hello_reply.proto_minor = c->cfg.proto_minor;
    m.u.hello_reply.fw_major = c->cfg.fw_major;
    m.u.hello_reply.fw_minor = c->cfg.fw_minor;
    m.u.hello_reply.fw_patch = c->cfg.fw_patch;
    m.u.hello_reply.axis_count = HIL_AXIS_COUNT;
    m.u.hello_reply.boot_counter = c->cfg.boot_counter;
    transmit(c, &m);
}

static void on_axis_enable(hil_card_t *c, uint8_t mask, uint8_t enable)
{
    uint8_t no_drive;
    uint8_t faulted;
    uint8_t newly;
    uint8_t axis;

    if (c->booting) {
        ack(c, HIL_FN_AXIS_ENABLE, HIL_ACK_REJECTED, mask);
        return;
    }
    if (!enable) {
        /* Disable is always accepted (§6.3). */
        uint8_t off = (uint8_t)(mask & c->enabled);
        disable(c, off);
        c->homing = (uint8_t)(c->homing & ~mask); /* the host's disable ends it (§6.9) */
        if (off) {
            event_mask(c, HIL_EVENT_DISABLE, off);
        }
        ack(c, HIL_FN_AXIS_ENABLE, HIL_ACK_OK, mask);
        return;
    }
    no_drive = (uint8_t)(mask & ~c->cfg.drive_mask);
    if (no_drive) {
        ack(c, HIL_FN_AXIS_ENABLE, HIL_ACK_REJECTED, no_drive);
        return;
    }
    faulted = (uint8_t)(mask & hil_card_fault_mask(c));
    if (faulted) {
        /* Homing mode: an axis on the switch of its limit fault may back off (§6.9). */
        uint8_t limits = c->hal.read_limits(c->hal.ctx);
        for (axis = 0; axis < HIL_AXIS_COUNT; axis++) {
            if ((faulted & bit(axis)) && backing_off(c, axis, limits)) {
                faulted = (uint8_t)(faulted & ~bit(axis));
            }
        }
    }
    if (faulted) {
        /* All or nothing: no axis is enabled. */
        ack(c, HIL_FN_AXIS_ENABLE, HIL_ACK_FAULT_ACTIVE, faulted);
        return;
    }
    newly = (uint8_t)(mask & ~c->enabled);
    for (axis = 0; axis < HIL_AXIS_COUNT; axis++) {
        if (!(mask & bit(axis))) {
            continue;
        }
        /* A newly enabled axis holds zero setpoint until its first Command:
         * set it before the amplifier is switched on (homing: velocity 0). */
        c->hal.drive_setpoint(c->hal.ctx, axis,
                              (c->homing & bit(axis)) ? HIL_MODE_VELOCITY : HIL_MODE_ACCELERATION, 0);
        if (newly & bit(axis)) {
            c->hal.drive_enable(c->hal.ctx, axis, true);
        }
    }
    c->enabled |= mask;
    if (newly) {
        event_mask(c, HIL_EVENT_ENABLE, newly);
    }
    if (mask) {
        feed_watchdog(c); /* enabling restarts the watchdog timer */
    }
    ack(c, HIL_FN_AXIS_ENABLE, HIL_ACK_OK, mask);
}

static void on_clear_fault(hil_card_t *c, uint8_t mask)
{
    uint8_t limits;
    uint8_t still = 0u;
    uint8_t cleared = 0u;
    uint8_t axis;

    if (c->booting) {
        ack(c, HIL_FN_CLEAR_FAULT, HIL_ACK_REJECTED, mask);
        return;
    }
    limits = c->hal.read_limits(c->hal.ctx);
    for (axis = 0; axis < HIL_AXIS_COUNT; axis++) {
        uint8_t fault = c->faults[axis];
        if (!(mask & bit(axis))) {
            continue;
        }
        /* The cause is still there: the axis sits on the switch of its fault. */
        if ((fault == HIL_FAULT_LIMIT_MIN && (limits & HIL_LIMIT_MIN(axis))) ||
            (fault == HIL_FAULT_LIMIT_MAX && (limits & HIL_LIMIT_MAX(axis)))) {
            still |= bit(axis);
            continue;
        }
        if (fault != HIL_FAULT_NONE) {
            cleared |= bit(axis);
        }
        c->faults[axis] = HIL_FAULT_NONE;
    }
    if (cleared) {
        event_mask(c, HIL_EVENT_CLEAR, cleared);
    }
    /* Clearing never enables an axis (§6.5). */
    if (still) {
        ack(c, HIL_FN_CLEAR_FAULT, HIL_ACK_REJECTED, still);
    } else {
        ack(c, HIL_FN_CLEAR_FAULT, HIL_ACK_OK, mask);
    }
}

static void on_homing(hil_card_t *c, uint8_t mask, uint8_t on)
{
    uint8_t no_drive = (uint8_t)(mask & ~c->cfg.drive_mask);
    if (c->booting) {
        ack(c, HIL_FN_HOMING, HIL_ACK_REJECTED, mask);
        return;
    }
    if (c->cfg.proto_major == 1u && c->cfg.proto_minor < 1u) {
        ack(c, HIL_FN_HOMING, HIL_ACK_REJECTED, 0u); /* a 1.0 card does not know it */
        return;
    }
    if (on && no_drive) {
        ack(c, HIL_FN_HOMING, HIL_ACK_REJECTED, no_drive);
        return;
    }
    if (on) {
        c->homing |= mask;
    } else {
        c->homing = (uint8_t)(c->homing & ~mask);
    }
    {
        hil_event_t ev = {0};
        ev.kind = HIL_EVENT_HOMING;
        ev.mask = c->homing;
        ev.code = on;
        ev.time_us = now_us(c);
        emit(c, &ev);
    }
    if (on) {
        release_open_switches(c, c->hal.read_limits(c->hal.ctx));
    }
    ack(c, HIL_FN_HOMING, HIL_ACK_OK, mask);
}

static void on_set_watchdog(hil_card_t *c, uint16_t timeout_ms)
{
    if (c->booting) {
        ack(c, HIL_FN_SET_WATCHDOG, HIL_ACK_REJECTED, 0u);
        return;
    }
    /* Takes effect from the next Command or enable (the running deadline stays). */
    c->watchdog_ms = timeout_ms;
    ack(c, HIL_FN_SET_WATCHDOG, HIL_ACK_OK, 0u);
}

static void on_estop(hil_card_t *c, uint8_t reason)
{
    uint8_t axis;
    /* In every state, BOOT included: the stop always wins. */
    disable(c, ALL_AXES);
    c->homing = 0u;
    for (axis = 0; axis < HIL_AXIS_COUNT; axis++) {
        latch(c, axis, HIL_FAULT_ESTOP, HIL_CAUSE_ESTOP, reason);
    }
    ack(c, HIL_FN_ESTOP, HIL_ACK_OK, ALL_AXES);
}

static void on_malformed(hil_card_t *c, const hil_frame_t *f, int rc)
{
    hil_event_t ev = {0};
    uint8_t function = HIL_FUNCTION_OF(f->id);
    c->stats.malformed++;
    ev.kind = HIL_EVENT_MALFORMED;
    ev.can_id = f->id;
    ev.code = (uint8_t)(-rc);
    ev.time_us = now_us(c);
    emit(c, &ev);
    switch (function) {
    case HIL_FN_ESTOP:
    case HIL_FN_AXIS_ENABLE:
    case HIL_FN_CLEAR_FAULT:
    case HIL_FN_SET_WATCHDOG:
    case HIL_FN_HOMING: ack(c, function, HIL_ACK_BAD_ARGUMENT, 0u); break;
    default:
        if (hil_dlc_of(function) < 0) {
            ack(c, function, HIL_ACK_REJECTED, 0u); /* unknown request */
        }
        break;
    }
}

void hil_card_rx(hil_card_t *card, const hil_frame_t *frame)
{
    hil_msg_t m;
    int rc;

    if (card == NULL || frame == NULL) {
        return;
    }
    card->stats.frames_rx++;
    if (frame->id > HIL_MAX_ARBITRATION_ID || HIL_NODE_OF(frame->id) != card->cfg.node_id) {
        card->stats.foreign++;
        return;
    }
    rc = hil_decode(frame, &m);
    if (rc != HIL_OK) {
        on_malformed(card, frame, rc);
        return;
    }
    switch (m.function) {
    case HIL_FN_SYNC: on_sync(card, m.u.sync.seq); break;
    case HIL_FN_COMMAND: on_command(card, &m.u.command); break;
    case HIL_FN_HELLO: on_hello(card); break; /* in any state; changes nothing (§6.1) */
    case HIL_FN_AXIS_ENABLE: on_axis_enable(card, m.u.axis_enable.axis_mask, m.u.axis_enable.enable); break;
    case HIL_FN_CLEAR_FAULT: on_clear_fault(card, m.u.clear_fault.axis_mask); break;
    case HIL_FN_SET_WATCHDOG: on_set_watchdog(card, m.u.set_watchdog.timeout_ms); break;
    case HIL_FN_HOMING: on_homing(card, m.u.homing.axis_mask, m.u.homing.on); break;
    case HIL_FN_ESTOP: on_estop(card, m.u.estop.reason); break;
    case HIL_FN_HOST_HEARTBEAT:
        /* Liveness only: the command watchdog protects the motion (§6.7). */
        card->host_hb_counter = m.u.host_heartbeat.counter;
        card->host_hb_seen = 1u;
        break;
    default:
        /* A card-to-host message with our node id (another card, or an echo):
         * never answered, so two cards with one id cannot ping-pong. */
        card->stats.ignored_frames++;
        break;
    }
}

/* --- time-driven work ------------------------------------------------------ */

void hil_card_poll(hil_card_t *card)
{
    uint32_t now;
    uint8_t axis;

    if (card == NULL) {
        return;
    }
    now = now_us(card);
    if (card->enabled || card->homing) {
        uint8_t limits = card->hal.read_limits(card->hal.ctx);
        if (card->homing) {
            release_open_switches(card, limits);
        }
        for (axis = 0; axis < HIL_AXIS_COUNT; axis++) {
            uint8_t code;
            if (!(card->enabled & bit(axis)) || backing_off(card, axis, limits)) {
                continue;
            }
            if (limits & HIL_LIMIT_MIN(axis)) {
                code = HIL_FAULT_LIMIT_MIN;
            } else if (limits & HIL_LIMIT_MAX(axis)) {
                code = HIL_FAULT_LIMIT_MAX;
            } else {
                continue;
            }
            disable(card, bit(axis));
            latch(card, axis, code, HIL_CAUSE_LIMIT, 0u);
        }
    }
    if (card->enabled && reached(now, card->wd_deadline_us)) {
        uint8_t tripped = card->enabled;
        disable(card, tripped);
        card->homing = 0u;
        for (axis = 0; axis < HIL_AXIS_COUNT; axis++) {
            if (tripped & bit(axis)) {
                latch(card, axis, HIL_FAULT_WATCHDOG, HIL_CAUSE_WATCHDOG, 0u);
            }
        }
    }
    if (reached(now, card->next_hb_us)) {
        hil_msg_t m;
        m.function = HIL_FN_CARD_HEARTBEAT;
        m.u.card_heartbeat.counter = card->hb_counter;
        m.u.card_heartbeat.state = hil_card_state(card);
        m.u.card_heartbeat.fault_mask = hil_card_fault_mask(card);
        m.u.card_heartbeat.boot_counter = card->cfg.boot_counter;
        transmit(card, &m);
        card->hb_counter = (uint8_t)(card->hb_counter + 1u);
        card->next_hb_us += HIL_HEARTBEAT_PERIOD_US;
        if (reached(now, card->next_hb_us)) {
            /* Polled too late for a whole period: no burst of stale beats. */
            card->next_hb_us = now + HIL_HEARTBEAT_PERIOD_US;
        }
    }
}

uint32_t hil_card_us_until_due(const hil_card_t *card, uint32_t now)
{
    uint32_t until;
    if (card == NULL || reached(now, card->next_hb_us)) {
        return 0u;
    }
    until = card->next_hb_us - now;
    if (card->enabled) {
        uint32_t wd;
        if (reached(now, card->wd_deadline_us)) {
            return 0u;
        }
        wd = card->wd_deadline_us - now;
        if (wd < until) {
            until = wd;
        }
    }
    return until;
}

int hil_card_fault(hil_card_t *card, uint8_t axis, uint8_t code)
{
    if (card == NULL) {
        return HIL_ERR_ARG;
    }
    if (axis >= HIL_AXIS_COUNT || code == HIL_FAULT_NONE || code > HIL_FAULT_MAX) {
        return HIL_ERR_RANGE;
    }
    if (code == HIL_FAULT_WATCHDOG || code == HIL_FAULT_ESTOP || code == HIL_FAULT_BUS) {
        disable(card, ALL_AXES);
        card->homing = 0u;
    } else {
        disable(card, bit(axis));
        if (code != HIL_FAULT_LIMIT_MIN && code != HIL_FAULT_LIMIT_MAX) {
            card->homing = (uint8_t)(card->homing & ~bit(axis));
        }
    }
    latch(card, axis, code, HIL_CAUSE_PORT, 0u);
    return HIL_OK;
}
