/*
 * hil_sim.h - the simulated card compiled: the C card (firmware_protocol/c/hil_card.c) on
 * the rig's RK4 physics (sim_backend/physics.py, integration.py), one call a frame.
 *
 * The host's half of the simulation, for sim_backend/c_sim.py (ctypes): the card's HAL is
 * implemented here on the plant, so no call goes back into Python while a frame is
 * handled. Every float is computed as the Python sim computes it (the same operations in
 * the same order; built with -ffp-contract=off and without fast-math), so the two give
 * the same bits: tests/sim_backend/test_c_sim.py holds them to it.
 */
#ifndef HIL_SIM_H
#define HIL_SIM_H

#include <stdint.h>

#include "hil_card.h"

#define HIL_SIM_MAX_PULSES 16
#define HIL_SIM_TRUTH_HISTORY 64
#define HIL_SIM_TRUTH_LEN 13 /* t, x, xd, th1, th2, thd1, thd2, F, a_eff, drive, contact, v_ref, n */

/* The return value of the calls: frames written to out (bits 0..15) and flags. */
#define HIL_SIM_EVENTS 0x10000      /* events are waiting in the event buffer */
#define HIL_SIM_NOISE_LOW 0x20000   /* fewer than 4 noise samples left: refill */
#define HIL_SIM_OVERFLOW 0x40000    /* the frame or event buffer was full (frames lost) */
#define HIL_SIM_NO_NOISE 0x80000    /* a latch found no noise sample (a zero was used) */
#define HIL_SIM_SHORT 0x100000      /* a frame written to out has fewer than 8 data bytes */

/* hil_sim_rx_pending: the input buffer's frames end before the first with this id (no
 * frame on the bus has it: an 11-bit id is at most 0x7FF, an invalid one is 0xFFFF). */
#define HIL_SIM_END_ID 0xFFFEu

/* The plant's and the card's numbers, as the Python sim holds them (index: HIL_SIM_P_*). */
enum {
    HIL_SIM_P_H, /* 1 / rk4_hz, s */
    HIL_SIM_P_US_PER_TICK,
    HIL_SIM_P_MTOT,
    HIL_SIM_P_KV,
    HIL_SIM_P_FMAX,
    HIL_SIM_P_AMAX,
    HIL_SIM_P_VMAX,
    HIL_SIM_P_TAU,
    HIL_SIM_P_E_HALF,
    HIL_SIM_P_E_FULL,
    HIL_SIM_P_STOP,
    HIL_SIM_P_LIMIT,
    /* AccConstants, in their order */
    HIL_SIM_P_K_MT,
    HIL_SIM_P_K_F_TILT,
    HIL_SIM_P_K_CA,
    HIL_SIM_P_K_SA,
    HIL_SIM_P_K_BC,
    HIL_SIM_P_K_FC,
    HIL_SIM_P_K_IVS,
    HIL_SIM_P_K_H1,
    HIL_SIM_P_K_GH1,
    HIL_SIM_P_K_LN1,
    HIL_SIM_P_K_BJ1,
    HIL_SIM_P_K_I_D,
    HIL_SIM_P_K_H2,
    HIL_SIM_P_K_GH2,
    HIL_SIM_P_K_LN2,
    HIL_SIM_P_K_BJ2,
    HIL_SIM_P_K_D11,
    HIL_SIM_P_K_D22,
    HIL_SIM_P_K_D1122,
    HIL_SIM_P_K_C12,
    /* the impact's h_j and D_jj (RigModel._hj, _djj) */
    HIL_SIM_P_HJ1,
    HIL_SIM_P_HJ2,
    HIL_SIM_P_DJJ1,
    HIL_SIM_P_DJJ2,
    /* the initial state */
    HIL_SIM_P_X0,
    HIL_SIM_P_XD0,
    HIL_SIM_P_TH1,
    HIL_SIM_P_TH2,
    HIL_SIM_P_THD1,
    HIL_SIM_P_THD2,
    /* encoders 0..3: counts per unit, noise (counts) */
    HIL_SIM_P_ENC_CPU0,
    HIL_SIM_P_ENC_NOISE0 = HIL_SIM_P_ENC_CPU0 + 4,
    HIL_SIM_P_COUNT = HIL_SIM_P_ENC_NOISE0 + 4
};

/* Integer settings (index: HIL_SIM_I_*). */
enum {
    HIL_SIM_I_N_LINKS,
    HIL_SIM_I_LOCKSTEP,
    HIL_SIM_I_TICKS_PER_PERIOD,
    HIL_SIM_I_N_ENCODERS,
    HIL_SIM_I_ENC_OFFSET0, /* 4 of them */
    HIL_SIM_I_N_PULSES = HIL_SIM_I_ENC_OFFSET0 + 4,
    HIL_SIM_I_PULSE0, /* start, end, on_pole per pulse */
    HIL_SIM_I_COUNT = HIL_SIM_I_PULSE0 + 3 * HIL_SIM_MAX_PULSES
};

/* An event of the card with what the port's log needs of that instant. */
typedef struct hil_sim_event {
    hil_event_t ev;
    int64_t ticks;   /* sub-steps since construction */
    double x_m;      /* the cart then */
    uint16_t wd_ms;  /* the card's watchdog timeout then */
} hil_sim_event_t;

typedef struct hil_sim_truth_entry {
    uint16_t seq;
    double v[HIL_SIM_TRUTH_LEN];
} hil_sim_truth_entry_t;

/* The scripted operator (sim_backend/operator.py: PoleRaise, SwitchPushOff, PoleSwing
 * carried out by Hands): its numbers (index HIL_SIM_OP_*) and ticks (HIL_SIM_OI_*). */
enum {
    HIL_SIM_OP_RAISE_T0,
    HIL_SIM_OP_RAISE_S,
    HIL_SIM_OP_RAISE_TARGET,
    HIL_SIM_OP_RAISE_K,
    HIL_SIM_OP_RAISE_D,
    HIL_SIM_OP_PUSH_FORCE,
    HIL_SIM_OP_PUSH_CLEAR,
    HIL_SIM_OP_PUSH_REST,
    HIL_SIM_OP_SWING_T0,
    HIL_SIM_OP_SWING_AMP1,
    HIL_SIM_OP_SWING_AMP2,
    HIL_SIM_OP_SWING_MOVE,
    HIL_SIM_OP_SWING_K,
    HIL_SIM_OP_SWING_D,
    HIL_SIM_OP_COUNT
};
enum {
    HIL_SIM_OI_RAISE,
    HIL_SIM_OI_RAISE_START,
    HIL_SIM_OI_RAISE_RELEASE,
    HIL_SIM_OI_RAISE_HAS_RELEASE_S,
    HIL_SIM_OI_RAISE_RELEASE_TICKS,
    HIL_SIM_OI_PUSH,
    HIL_SIM_OI_PUSH_DELAY_TICKS,
    HIL_SIM_OI_SWING,
    HIL_SIM_OI_SWING_START,
    HIL_SIM_OI_SWING_RELEASE,
    HIL_SIM_OI_COUNT
};

/* An operator's note (hil_sim_event_t.ev.kind; ev.code is one of HIL_SIM_NOTE_*). */
#define HIL_SIM_EVENT_OPERATOR 100u
enum {
    HIL_SIM_NOTE_SWING_RELEASE = 1,
    HIL_SIM_NOTE_SWING_TAKE,
    HIL_SIM_NOTE_RAISE_RELEASE_DRIVE,
    HIL_SIM_NOTE_RAISE_RELEASE_HELD,
    HIL_SIM_NOTE_RAISE_TAKE,
    HIL_SIM_NOTE_CART_RELEASE,
    HIL_SIM_NOTE_PUSH_MAX,
    HIL_SIM_NOTE_PUSH_MIN
};

typedef struct hil_sim_hands {
    int on;
    double op[HIL_SIM_OP_COUNT];
    int64_t oi[HIL_SIM_OI_COUNT];
    int gripped;
    double grip[2];
    int released;
    int enabled_seen;
    int64_t enabled_at;
    int resting;
    int64_t rest_tick;
    int push_side;
    int swing_gripped;
    double swing_grip[2];
} hil_sim_hands_t;

typedef struct hil_sim {
    hil_card_t card;
    hil_hal_t hal;
    /* parameters */
    double p[HIL_SIM_P_COUNT];
    int64_t ip[HIL_SIM_I_COUNT];
    double pulse_force[HIL_SIM_MAX_PULSES];
    /* plant */
    int64_t n_sub;
    double x, xd, th[2], thd[2];
    double a_lag, a_eff, v_ref;
    int drive;
    int contact;
    int tq_on;    /* link torques act in this run of sub-steps (a hand) */
    double tq[2];
    hil_sim_hands_t hands;
    /* card side of the HAL */
    int64_t ticks, boot_tick;
    int synced;
    int enabled;
    double setpoint;
    int velocity_mode;
    int latched;
    double latch_v[HIL_SIM_TRUTH_LEN];
    /* buffers, owned by the caller */
    const hil_frame_t *in;
    uint32_t in_cap;
    double *last; /* the last latch's truth, then its seq (HIL_SIM_TRUTH_LEN + 1) */
    hil_frame_t *out;
    uint32_t out_cap, n_out;
    hil_sim_event_t *events;
    uint32_t ev_cap, n_events;
    double *noise;
    uint32_t noise_len, noise_pos;
    int flags;
    /* the truth latched at the last Syncs, oldest first */
    hil_sim_truth_entry_t hist[HIL_SIM_TRUTH_HISTORY];
    uint32_t hist_len;
} hil_sim_t;

size_t hil_sim_sizeof(void);
/* Set up the plant and boot the card (BOOT -> READY at once, as the Python card).
 * Returns HIL_OK or hil_card_init's error. */
int hil_sim_init(hil_sim_t *s, const double *p, const int64_t *ip, const double *pulse_force,
                 const hil_card_config_t *cfg, hil_frame_t *out, uint32_t out_cap,
                 hil_sim_event_t *events, uint32_t ev_cap, double *noise, uint32_t noise_len);
/* A scripted operator at the rig (before the first frame). */
void hil_sim_set_operator(hil_sim_t *s, const double *op, const int64_t *oi);
/* One frame from the host; target_ticks >= 0 (real time): advance to it first.
 * Returns the frames written to out and HIL_SIM_* flags. */
int hil_sim_rx(hil_sim_t *s, const hil_frame_t *frame, int64_t target_ticks);
/* The caller's input buffer of hil_sim_rx_batch, and where each latch copies its truth
 * and then its seq (HIL_SIM_TRUTH_LEN + 1 doubles, the seq -1 before the first; may be
 * NULL). */
void hil_sim_set_buffers(hil_sim_t *s, const hil_frame_t *in, uint32_t cap, double *last);
/* hil_sim_rx for the first n frames of the input buffer, in order, in one call (their
 * frames, events and flags together). */
int hil_sim_rx_batch(hil_sim_t *s, uint32_t n, int64_t target_ticks);
/* Lockstep: hil_sim_rx_batch(s, n, -1) for the frames of the input buffer before the first
 * whose id is HIL_SIM_END_ID (at most the buffer's capacity); one argument to convert
 * instead of three (the cycle's one call from Python). */
int hil_sim_rx_pending(hil_sim_t *s);
/* Real time: advance the plant to target_ticks. */
int hil_sim_advance_to(hil_sim_t *s, int64_t target_ticks);
/* A reset of the card with boot_counter; the plant keeps moving. */
int hil_sim_reboot(hil_sim_t *s, uint8_t boot_counter);
/* hil_card_fault on the card; *rc its result. */
int hil_sim_fault(hil_sim_t *s, uint8_t axis, uint8_t code, int *rc);
/* The noise samples not used yet moved to the buffer's start; returns their number. */
uint32_t hil_sim_noise_compact(hil_sim_t *s);
hil_card_t *hil_sim_card(hil_sim_t *s);
int64_t hil_sim_ticks(const hil_sim_t *s);   /* sub-steps since construction */
int hil_sim_enabled(const hil_sim_t *s);     /* the drive of axis 0, as the HAL set it */
uint32_t hil_sim_n_events(const hil_sim_t *s); /* events of the last call */
/* hil_sim_rx with the frame's fields (len bytes at data, at most 8 copied). */
int hil_sim_rx_raw(hil_sim_t *s, uint16_t id, uint8_t dlc, const uint8_t *data, uint32_t len,
                   int64_t target_ticks);
/* Ground truth now (HIL_SIM_TRUTH_LEN values). */
void hil_sim_truth(const hil_sim_t *s, double *out);
/* Ground truth latched at the Sync seq; 0 if it is not among the last 64. */
int hil_sim_truth_for(const hil_sim_t *s, uint16_t seq, double *out);
/* The plant's whole state: n_sub, x, xd, th1, th2, thd1, thd2, a_lag, a_eff, v_ref, drive,
 * contact, ticks (as doubles; ticks and n_sub exact below 2^53). */
void hil_sim_state(const hil_sim_t *s, double *out);
/* Place the rig (set_state: the servo references reset to the motion). */
void hil_sim_set_state(hil_sim_t *s, double x, double xd, double th1, double th2, double thd1,
                       double thd2);

#endif /* HIL_SIM_H */
