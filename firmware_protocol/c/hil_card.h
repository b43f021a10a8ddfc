/*
 * hil_card.h - the motion card's side of the protocol: its state machine.
 *
 * Behaves as firmware_protocol/PROTOCOL.md and the simulated card
 * (sim_backend/firmware.py) do: the handshake, enable and disable, SYNC
 * latching, the command watchdog, limit switches, e-stop, clear-fault, the
 * heartbeat, fault events, the boot counter and the homing mode (1.1, §6.9). tests/sim_backend/
 * test_conformance.py runs the same tests against both.
 *
 * A port implements the small hardware interface hil_hal_t (read the clock,
 * latch the encoders, read the limit switches, enable a drive and give it a
 * setpoint, queue a frame for transmission) and calls three functions:
 *
 *     hil_card_init(&card, &hal, &config);   once, drives disabled (BOOT)
 *     hil_card_start(&card);                 when the hardware is ready (READY)
 *     hil_card_rx(&card, &frame);            for every received frame
 *     hil_card_poll(&card);                  at 1 kHz or faster
 *
 * No heap, no floating point, nothing blocks: every call returns in bounded
 * time, so rx may run in the CAN receive interrupt and poll in a timer
 * interrupt. The card is not reentrant: hil_card_rx, hil_card_poll and
 * hil_card_fault MUST NOT preempt one another (run them at one interrupt
 * priority, or all from the main loop). docs/porting.md is the porting guide.
 */
#ifndef HIL_CARD_H
#define HIL_CARD_H

#include "hil_protocol.h"

#ifdef __cplusplus
extern "C" {
#endif

#define HIL_FW_VERSION_MAJOR 1u
#define HIL_FW_VERSION_MINOR 1u
#define HIL_FW_VERSION_PATCH 0u

/* read_limits() result: one bit per switch, active (pressed) = 1. */
#define HIL_LIMIT_MIN(axis) ((uint8_t)(1u << (axis)))
#define HIL_LIMIT_MAX(axis) ((uint8_t)(0x10u << (axis)))

/* --- events: what the card did, for the port's log (optional) -------------- */

#define HIL_EVENT_FAULT 1u     /* a fault was latched: axis, code, cause, reason */
#define HIL_EVENT_ENABLE 2u    /* the host enabled the drives in mask */
#define HIL_EVENT_DISABLE 3u   /* the host disabled the drives in mask */
#define HIL_EVENT_CLEAR 4u     /* the host cleared the faults in mask */
#define HIL_EVENT_MALFORMED 5u /* a frame for this node was dropped: can_id, code = -error */
#define HIL_EVENT_TX_FAILED 6u /* hal.send refused a frame: can_id */
#define HIL_EVENT_HOMING 7u    /* homing mode: mask now in it (code 1 on, 0 off) */
#define HIL_EVENT_RELEASE 8u   /* homing mode: the limit faults in mask released (switch open) */

/* Why a fault was latched (hil_event_t.cause). */
#define HIL_CAUSE_WATCHDOG 1u /* no Command for watchdog_ms */
#define HIL_CAUSE_LIMIT 2u    /* a limit switch while the drive was enabled */
#define HIL_CAUSE_ESTOP 3u    /* an EStop frame; reason is its reason byte */
#define HIL_CAUSE_PORT 4u     /* hil_card_fault() (amplifier fault, bus-off, ...) */

typedef struct hil_event {
    uint8_t kind;
    uint8_t axis;
    uint8_t code;  /* HIL_FAULT_* for HIL_EVENT_FAULT; -HIL_ERR_* for MALFORMED */
    uint8_t mask;
    uint8_t cause;
    uint8_t reason;
    uint16_t can_id;
    uint32_t time_us;
} hil_event_t;

/* --- the hardware abstraction a port implements --------------------------- */

typedef struct hil_hal {
    void *ctx; /* passed to every function */
    /* Free-running microsecond clock since boot (wraps at 2^32). */
    uint32_t (*now_us)(void *ctx);
    /* Latch all four encoder counts at one instant (a timer in encoder mode:
     * read its CNT register; axes without an encoder give 0). Called once per
     * Sync, on its reception. */
    void (*latch_encoders)(void *ctx, int32_t counts[HIL_AXIS_COUNT]);
    /* The limit switches now: HIL_LIMIT_MIN(axis) | HIL_LIMIT_MAX(axis) bits. */
    uint8_t (*read_limits)(void *ctx);
    /* Enable or disable the amplifier of `axis` (only axes in drive_mask).
     * Disabling MUST take effect at once (the amplifier's enable line). */
    void (*drive_enable)(void *ctx, uint8_t axis, bool enable);
    /* New setpoint of `axis`: 1e-6 m/s^2 (HIL_MODE_ACCELERATION) or 1e-6 m/s
     * (HIL_MODE_VELOCITY); the port clamps it to its own limits. */
    void (*drive_setpoint)(void *ctx, uint8_t axis, uint8_t mode, int32_t setpoint_micro);
    /* Queue one frame for transmission; MUST NOT wait for the bus. Return
     * false if the queue is full (counted in stats.tx_failed). */
    bool (*send)(void *ctx, const hil_frame_t *frame);
    /* Optional (may be NULL): something worth logging happened. */
    void (*event)(void *ctx, const hil_event_t *event);
} hil_hal_t;

typedef struct hil_card_config {
    uint8_t node_id;      /* 1..15 (DIP switches) */
    uint8_t boot_counter; /* this boot's count, kept by the port (e.g. a backup register) */
    uint8_t drive_mask;   /* axes fitted with a drive; only these can be enabled */
    uint8_t fw_major, fw_minor, fw_patch;
    uint8_t proto_major, proto_minor; /* announced in HelloReply */
    uint16_t watchdog_ms;             /* command watchdog after boot, 10..60000 */
} hil_card_config_t;

typedef struct hil_card_stats {
    uint32_t frames_rx;        /* every frame given to hil_card_rx */
    uint32_t malformed;        /* frames for this node that failed to decode (dropped) */
    uint32_t foreign;          /* frames for another node, or not an 11-bit id */
    uint32_t ignored_frames;   /* well-formed card-to-host frames with this node id */
    uint32_t ignored_commands; /* Commands for an axis without a drive or not enabled */
    uint32_t syncs;            /* Syncs answered */
    uint32_t commands;         /* Commands received (applied or not) */
    uint32_t faults_latched;   /* faults latched on any axis */
    uint32_t tx_failed;        /* frames hal.send refused */
} hil_card_stats_t;

/* The card's whole state; the port allocates it (statically). Read it through
 * the functions below, not the fields. */
typedef struct hil_card {
    hil_hal_t hal;
    hil_card_config_t cfg;
    uint8_t booting;
    uint8_t enabled;            /* mask of enabled drives */
    uint8_t homing;             /* mask of axes in homing mode (protocol 1.1, §6.9) */
    uint8_t faults[HIL_AXIS_COUNT];
    uint8_t hb_counter;
    uint8_t host_hb_counter;
    uint8_t host_hb_seen;
    uint16_t watchdog_ms;
    uint32_t wd_deadline_us;    /* the watchdog trips when the clock reaches it */
    uint32_t next_hb_us;        /* the next CardHeartbeat is due then */
    hil_card_stats_t stats;
} hil_card_t;

/* A configuration with the defaults: node 1, boot counter 1, a drive on
 * axis 0 only, this firmware's and protocol's versions, 100 ms watchdog. */
void hil_card_default_config(hil_card_config_t *cfg);

/* Reset the card: state BOOT, every drive disabled (hal.drive_enable(axis,
 * false) and a zero setpoint for each axis of drive_mask), no faults, the
 * heartbeat counter at 0. Returns HIL_OK, HIL_ERR_ARG (a NULL pointer or a
 * required HAL function missing), HIL_ERR_NODE or HIL_ERR_RANGE (watchdog_ms,
 * drive_mask bits 4..7). */
int hil_card_init(hil_card_t *card, const hil_hal_t *hal, const hil_card_config_t *cfg);

/* The hardware is ready: BOOT -> READY (requests are REJECTED before). */
void hil_card_start(hil_card_t *card);

/* Handle one received frame (any id: frames of other nodes are counted and
 * ignored; malformed ones dropped, some answered with an Ack). */
void hil_card_rx(hil_card_t *card, const hil_frame_t *frame);

/* The time-driven work: the limit switches and the command watchdog of the
 * enabled drives, and the 10 Hz heartbeat. Call it at 1 kHz or faster; the
 * watchdog and limits act with the resolution of these calls. */
void hil_card_poll(hil_card_t *card);

/* Microseconds from `now_us` until hil_card_poll has time-driven work (the
 * heartbeat, the watchdog deadline); 0 if it is due. Limit switches are not
 * timed: poll whenever they may have changed. For tickless ports and the
 * host simulation. */
uint32_t hil_card_us_until_due(const hil_card_t *card, uint32_t now_us);

/* A fault the port detected (HIL_FAULT_DRIVE for an amplifier fault input,
 * HIL_FAULT_BUS for bus-off or an overrun, or any other code): latched on
 * `axis` with a FaultEvent; WATCHDOG, ESTOP and BUS disable every drive,
 * others that axis only. Returns HIL_OK, HIL_ERR_ARG, or HIL_ERR_RANGE (axis
 * outside 0..3, code NONE or unknown). */
int hil_card_fault(hil_card_t *card, uint8_t axis, uint8_t code);

uint8_t hil_card_state(const hil_card_t *card);        /* HIL_STATE_* */
uint8_t hil_card_fault_mask(const hil_card_t *card);   /* bit i: axis i faulted */
uint8_t hil_card_enabled_mask(const hil_card_t *card); /* bit i: drive i enabled */
uint8_t hil_card_homing_mask(const hil_card_t *card);  /* bit i: axis i in homing mode */
uint8_t hil_card_fault_of(const hil_card_t *card, uint8_t axis);
uint16_t hil_card_watchdog_ms(const hil_card_t *card);
/* Counter of the last HostHeartbeat since boot, or -1 if none came. */
int hil_card_last_host_heartbeat(const hil_card_t *card);
void hil_card_get_stats(const hil_card_t *card, hil_card_stats_t *out);
/* sizeof(hil_card_t), for hosts that allocate it without this header (ctypes). */
size_t hil_card_sizeof(void);

#ifdef __cplusplus
}
#endif

#endif /* HIL_CARD_H */
