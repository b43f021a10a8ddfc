/*
 * hil_sim.c - the simulated card compiled (see hil_sim.h).
 *
 * Each function here is the C twin of a piece of the Python sim, named in its comment;
 * the expressions are the Python ones, operation for operation and in the same order
 * (C and Python both evaluate a + b + c as (a + b) + c, and -c * y as (-c) * y). The
 * library is built with -ffp-contract=off (no fused multiply-add) and without fast-math,
 * and sin, cos, tanh are the C library's, which CPython's math module calls too.
 */
#include "hil_sim.h"

#include <math.h>
#include <string.h>

#define P(name) (s->p[HIL_SIM_P_##name])

/* Python's max(a, b) and min(a, b): the first argument unless the second is larger
 * (smaller); the same float for signed zeros too. */
static double py_max(double a, double b) { return b > a ? b : a; }
static double py_min(double a, double b) { return b < a ? b : a; }

/* --- the plant: sim_backend/physics.py, integration.py ---------------------------- */

/* CartPendulum._drive_force */
static double drive_force(const hil_sim_t *s, double a_ref, double v_ref, double xd)
{
    double f = P(MTOT) * a_ref + P(KV) * (v_ref - xd);
    double fmax = P(FMAX);
    return f > fmax ? fmax : (f < -fmax ? -fmax : f);
}

/* CartPendulum._impact via RigModel.impact_rate_jump (rhs, solve_d) */
static void impact(hil_sim_t *s)
{
    double xd = s->xd;
    if (s->ip[HIL_SIM_I_N_LINKS] == 1) {
        double b1 = -P(HJ1) * cos(s->th[0]);
        double d = (b1 * xd) / P(DJJ1);
        s->thd[0] = s->thd[0] + d;
    } else {
        double b1 = -P(HJ1) * cos(s->th[0]);
        double b2 = -P(HJ2) * cos(s->th[1]);
        double d12 = P(K_C12) * cos(s->th[0] - s->th[1]);
        double d11 = P(DJJ1), d22 = P(DJJ2);
        double v0 = b1 * xd, v1 = b2 * xd;
        double det = d11 * d22 - d12 * d12;
        double j0 = (d22 * v0 - d12 * v1) / det;
        double j1 = (d11 * v1 - d12 * v0) / det;
        s->thd[0] = s->thd[0] + j0;
        s->thd[1] = s->thd[1] + j1;
    }
    s->xd = 0.0;
}

/* CartPendulum._rail */
static void rail(hil_sim_t *s)
{
    double stop = P(STOP);
    double x = s->x;
    if (x >= stop || x <= -stop) {
        int side = x > 0.0 ? 1 : -1;
        s->x = (double)side * stop;
        if (s->xd * (double)side > 0.0) {
            impact(s);
        }
        s->xd = 0.0;
        s->contact = side;
    } else {
        s->contact = 0;
    }
}

/* One sub-step's servo references (RigIntegrator._servo_refs, one loop turn). */
typedef struct refs {
    double g0, gm, ge, v0, vm, ve, a_lag, a_eff;
} refs_t;

typedef struct servo {
    int velocity_mode;
    double sp, fext, a_lag, v_ref;
} servo_t;

static void servo_start(const hil_sim_t *s, servo_t *sv, double setpoint, int velocity_mode,
                        double fext)
{
    double amax = P(AMAX), vmax = P(VMAX);
    sv->velocity_mode = velocity_mode;
    sv->fext = fext;
    sv->a_lag = s->a_lag;
    sv->v_ref = s->v_ref;
    if (velocity_mode) {
        sv->sp = py_min(py_max(setpoint, -vmax), vmax);
    } else {
        sv->sp = py_min(py_max(setpoint, -amax), amax);
    }
}

static void servo_next(const hil_sim_t *s, servo_t *sv, refs_t *r)
{
    double h = P(H);
    double hh = 0.5 * h;
    double mt = P(MTOT);
    double amax = P(AMAX), vmax = P(VMAX);
    double tau = P(TAU), e_half = P(E_HALF), e_full = P(E_FULL);
    double neg_vmax = -vmax;
    double fext = sv->fext;
    double sp = sv->sp;
    double a_lag = sv->a_lag, v_ref = sv->v_ref;
    if (sv->velocity_mode) {
        double dv_min = -amax * h, dv_max = amax * h;
        double dv = py_min(py_max(sp - v_ref, dv_min), dv_max);
        double a = dv / h;
        double ff = mt * a + fext - fext;
        double v_end = v_ref + dv;
        r->g0 = ff;
        r->gm = ff;
        r->ge = ff;
        r->v0 = v_ref;
        r->vm = v_ref + 0.5 * dv;
        r->ve = v_end;
        r->a_lag = a;
        r->a_eff = a;
        sv->a_lag = a;
        sv->v_ref = v_end;
        return;
    }
    {
        double rise_half = 1.0 - e_half, rise_full = 1.0 - e_full;
        double sp_hh = sp * hh, sp_h = sp * h;
        double a0, v0, am, vm, ae, ve, da;
        if (v_ref >= vmax) {
            a0 = a_lag > 0.0 ? 0.0 : a_lag;
            v0 = vmax;
        } else if (v_ref <= neg_vmax) {
            a0 = a_lag < 0.0 ? 0.0 : a_lag;
            v0 = neg_vmax;
        } else {
            a0 = a_lag;
            v0 = v_ref;
        }
        da = a_lag - sp;
        am = sp + da * e_half;
        vm = v_ref + sp_hh + da * tau * rise_half;
        if (vm >= vmax) {
            am = am > 0.0 ? 0.0 : am;
            vm = vmax;
        } else if (vm <= neg_vmax) {
            am = am < 0.0 ? 0.0 : am;
            vm = neg_vmax;
        }
        a_lag = sp + da * e_full;
        ae = a_lag;
        ve = v_ref + sp_h + da * tau * rise_full;
        if (ve >= vmax) {
            ae = ae > 0.0 ? 0.0 : ae;
            ve = vmax;
        } else if (ve <= neg_vmax) {
            ae = ae < 0.0 ? 0.0 : ae;
            ve = neg_vmax;
        }
        r->g0 = mt * a0 + fext - fext;
        r->gm = mt * am + fext - fext;
        r->ge = mt * ae + fext - fext;
        r->v0 = v0;
        r->vm = vm;
        r->ve = ve;
        r->a_lag = a_lag;
        r->a_eff = ae;
        sv->a_lag = a_lag;
        sv->v_ref = ve;
    }
}

/* The stage's cart force: the saturated drive force plus the external force. */
static double stage_force(double g, double kv, double vref, double v, double fmax, double fext)
{
    double f = g + kv * (vref - v);
    f = f > fmax ? fmax : (f < -fmax ? -fmax : f);
    return f + fext;
}

/* RigIntegrator._integrate_1's stage: (xdd, thdd) of one link. */
static void acc1(const hil_sim_t *s, double v, double p1, double w1, double fc, double fp,
                 int contact, double *kv_out, double *ka_out)
{
    double mt = P(K_MT), f_tilt = P(K_F_TILT), ca = P(K_CA), sa = P(K_SA), bc = P(K_BC);
    double fcoul = P(K_FC), ivs = P(K_IVS), h1 = P(K_H1), gh1 = P(K_GH1), ln1 = P(K_LN1);
    double bj1 = P(K_BJ1), i_d = P(K_I_D);
    double neg_h1 = -h1;
    double s1 = sin(p1);
    double c1 = cos(p1);
    double b1 = neg_h1 * c1;
    double f0 = fc + fp + f_tilt - bc * v - fcoul * tanh(v * ivs) - h1 * s1 * w1 * w1;
    double f1 = gh1 * (s1 * ca - c1 * sa) - bj1 * w1 - ln1 * c1 * fp;
    double k = (f0 - b1 * f1 * i_d) / (mt - b1 * b1 * i_d);
    if (contact && k * (double)contact > 0.0) {
        k = 0.0;
    }
    *kv_out = k;
    *ka_out = (f1 - b1 * k) * i_d;
}

/* RigIntegrator._integrate_2's stage: (xdd, thdd1, thdd2) of two links. */
static void acc2(const hil_sim_t *s, double v, double p1, double w1, double p2, double w2,
                 double fc, double fp, int contact, double *kv_out, double *ka_out,
                 double *kb_out)
{
    double mt = P(K_MT), f_tilt = P(K_F_TILT), ca = P(K_CA), sa = P(K_SA), bc = P(K_BC);
    double fcoul = P(K_FC), ivs = P(K_IVS), h1 = P(K_H1), gh1 = P(K_GH1), ln1 = P(K_LN1);
    double bj1 = P(K_BJ1);
    double h2 = P(K_H2), gh2 = P(K_GH2), ln2 = P(K_LN2), bj2 = P(K_BJ2);
    double d11 = P(K_D11), d22 = P(K_D22), d1122 = P(K_D1122), c12 = P(K_C12);
    double neg_h1 = -h1, neg_h2 = -h2;
    double s1 = sin(p1);
    double c1 = cos(p1);
    double s2 = sin(p2);
    double c2 = cos(p2);
    double d = p1 - p2;
    double s12 = sin(d);
    double d12 = c12 * cos(d);
    double b1 = neg_h1 * c1;
    double b2 = neg_h2 * c2;
    double rel = bj2 * (w2 - w1);
    double f0 = fc + fp + f_tilt - bc * v - fcoul * tanh(v * ivs) - h1 * s1 * w1 * w1 -
                h2 * s2 * w2 * w2;
    double f1 = gh1 * (s1 * ca - c1 * sa) - bj1 * w1 + rel - ln1 * c1 * fp - c12 * s12 * w2 * w2;
    double f2 = gh2 * (s2 * ca - c2 * sa) - rel - ln2 * c2 * fp + c12 * s12 * w1 * w1;
    double i_det = 1.0 / (d1122 - d12 * d12);
    double y1 = (d22 * f1 - d12 * f2) * i_det;
    double y2 = (d11 * f2 - d12 * f1) * i_det;
    double z1 = (d22 * b1 - d12 * b2) * i_det;
    double z2 = (d11 * b2 - d12 * b1) * i_det;
    double k = (f0 - b1 * y1 - b2 * y2) / (mt - b1 * z1 - b2 * z2);
    if (contact && k * (double)contact > 0.0) {
        k = 0.0;
    }
    *kv_out = k;
    *ka_out = y1 - z1 * k;
    *kb_out = y2 - z2 * k;
}

/* RigModel._make_acc_torques: the link torques' share superposed on the dynamics
 * without contact, then the end-stop clamp (acc1t / acc2t). */
static void acc_torques(const hil_sim_t *s, double v, double p1, double w1, double p2,
                        double w2, double fc, double fp, int contact, double *kv_out,
                        double *ka_out, double *kb_out)
{
    double mt = P(MTOT);
    double xdd0, xdd, dx;
    if (s->ip[HIL_SIM_I_N_LINKS] == 1) {
        double thdd0;
        double h1 = P(HJ1);
        double i_d = 1.0 / P(DJJ1);
        double tau = s->tq[0];
        double b1;
        acc1(s, v, p1, w1, fc, fp, 0, &xdd0, &thdd0);
        b1 = -h1 * cos(p1);
        dx = -b1 * tau * i_d / (mt - b1 * b1 * i_d);
        xdd = xdd0 + dx;
        if (contact && xdd * (double)contact > 0.0) {
            xdd = 0.0;
        }
        *kv_out = xdd;
        *ka_out = thdd0 + (tau - b1 * (xdd - xdd0)) * i_d;
        *kb_out = 0.0;
    } else {
        double a1, a2;
        double h1 = P(HJ1), h2 = P(HJ2), d11 = P(DJJ1), d22 = P(DJJ2), c12 = P(K_C12);
        double t1 = s->tq[0], t2 = s->tq[1];
        double b1, b2, d12, i_det, y1, y2, z1, z2, ddx;
        acc2(s, v, p1, w1, p2, w2, fc, fp, 0, &xdd0, &a1, &a2);
        b1 = -h1 * cos(p1);
        b2 = -h2 * cos(p2);
        d12 = c12 * cos(p1 - p2);
        i_det = 1.0 / (d11 * d22 - d12 * d12);
        y1 = (d22 * t1 - d12 * t2) * i_det;
        y2 = (d11 * t2 - d12 * t1) * i_det;
        z1 = (d22 * b1 - d12 * b2) * i_det;
        z2 = (d11 * b2 - d12 * b1) * i_det;
        dx = -(b1 * y1 + b2 * y2) / (mt - b1 * z1 - b2 * z2);
        xdd = xdd0 + dx;
        if (contact && xdd * (double)contact > 0.0) {
            xdd = 0.0;
        }
        ddx = xdd - xdd0;
        *kv_out = xdd;
        *ka_out = a1 + y1 - z1 * ddx;
        *kb_out = a2 + y2 - z2 * ddx;
    }
}

/* One RK4 stage's dynamics: the written-out one or two links, or with link torques. */
static void stage(const hil_sim_t *s, int two, double v, double p1, double w1, double p2,
                  double w2, double fc, double fp, int contact, double *kv, double *ka,
                  double *kb)
{
    if (s->tq_on) {
        acc_torques(s, v, p1, w1, p2, w2, fc, fp, contact, kv, ka, kb);
    } else if (two) {
        acc2(s, v, p1, w1, p2, w2, fc, fp, contact, kv, ka, kb);
    } else {
        acc1(s, v, p1, w1, fc, fp, contact, kv, ka);
        *kb = 0.0;
    }
}

/* CartPendulum._integrate with RigIntegrator._integrate_1 / _integrate_2: n_sub
 * sub-steps, stopping after the first that ends at |x| >= limit_m; returns those taken. */
static int64_t integrate(hil_sim_t *s, int64_t n_sub, double setpoint, int velocity_mode,
                         double fext, double fp, double limit_m)
{
    double h = P(H);
    double hh = 0.5 * h;
    double w = h / 6.0;
    double kv = P(KV);
    double fmax = P(FMAX);
    double stop = P(STOP);
    double neg_stop = -stop;
    double neg_limit = -limit_m;
    int two = s->ip[HIL_SIM_I_N_LINKS] == 2;
    int drive = s->drive;
    double x = s->x, xd = s->xd;
    double th1 = s->th[0], thd1 = s->thd[0];
    double th2 = two ? s->th[1] : 0.0, thd2 = two ? s->thd[1] : 0.0;
    int contact = s->contact;
    double fc = fext;
    servo_t sv;
    refs_t r;
    int64_t done = 0;
    memset(&r, 0, sizeof r);
    memset(&sv, 0, sizeof sv);
    if (drive) {
        servo_start(s, &sv, setpoint, velocity_mode, fext);
    }
    while (done < n_sub) {
        double k1v, k1a, k1b = 0.0, k2v, k2a, k2b = 0.0, k3v, k3a, k3b = 0.0;
        double k4v, k4a, k4b = 0.0;
        double k2x, k2t, k2u = 0.0, k3x, k3t, k3u = 0.0, k4x, k4t, k4u = 0.0;
        double v;
        done++;
        if (drive) {
            servo_next(s, &sv, &r);
        }
        /* stage 1 */
        v = xd;
        if (drive) {
            fc = stage_force(r.g0, kv, r.v0, v, fmax, fext);
        }
        stage(s, two, v, th1, thd1, th2, thd2, fc, fp, contact, &k1v, &k1a, &k1b);
        /* stage 2 */
        k2x = v = xd + hh * k1v;
        k2t = thd1 + hh * k1a;
        if (drive) {
            fc = stage_force(r.gm, kv, r.vm, v, fmax, fext);
        }
        k2u = thd2 + hh * k1b;
        stage(s, two, v, th1 + hh * thd1, k2t, th2 + hh * thd2, k2u, fc, fp, contact, &k2v,
              &k2a, &k2b);
        /* stage 3 */
        k3x = v = xd + hh * k2v;
        k3t = thd1 + hh * k2a;
        if (drive) {
            fc = stage_force(r.gm, kv, r.vm, v, fmax, fext);
        }
        k3u = thd2 + hh * k2b;
        stage(s, two, v, th1 + hh * k2t, k3t, th2 + hh * k2u, k3u, fc, fp, contact, &k3v, &k3a,
              &k3b);
        /* stage 4 */
        k4x = v = xd + h * k3v;
        k4t = thd1 + h * k3a;
        if (drive) {
            fc = stage_force(r.ge, kv, r.ve, v, fmax, fext);
        }
        k4u = thd2 + h * k3b;
        stage(s, two, v, th1 + h * k3t, k4t, th2 + h * k3u, k4u, fc, fp, contact, &k4v, &k4a,
              &k4b);

        x += w * (xd + 2.0 * (k2x + k3x) + k4x);
        xd += w * (k1v + 2.0 * (k2v + k3v) + k4v);
        th1 += w * (thd1 + 2.0 * (k2t + k3t) + k4t);
        thd1 += w * (k1a + 2.0 * (k2a + k3a) + k4a);
        if (two) {
            th2 += w * (thd2 + 2.0 * (k2u + k3u) + k4u);
            thd2 += w * (k1b + 2.0 * (k2b + k3b) + k4b);
        }

        if (contact || x >= stop || x <= neg_stop) {
            s->x = x;
            s->xd = xd;
            s->th[0] = th1;
            s->thd[0] = thd1;
            if (two) {
                s->th[1] = th2;
                s->thd[1] = thd2;
            }
            rail(s);
            x = s->x;
            xd = s->xd;
            thd1 = s->thd[0];
            if (two) {
                thd2 = s->thd[1];
            }
            contact = s->contact;
        }
        if (x >= limit_m || x <= neg_limit) {
            break;
        }
    }
    s->x = x;
    s->xd = xd;
    s->th[0] = th1;
    s->thd[0] = thd1;
    if (two) {
        s->th[1] = th2;
        s->thd[1] = thd2;
    }
    s->contact = contact;
    if (done) {
        if (drive) {
            s->v_ref = r.ve;
            s->a_lag = r.a_lag;
            s->a_eff = r.a_eff;
        } else {
            s->v_ref = s->xd;
            s->a_lag = 0.0;
            s->a_eff = 0.0;
        }
    }
    s->n_sub += done;
    return done;
}

/* CartPendulum.step_substeps */
static int64_t step_substeps(hil_sim_t *s, int64_t n_sub, double setpoint, int velocity_mode,
                             int drive, double fext, double fp, int stop_at_limit)
{
    s->drive = drive;
    if (n_sub == 0) {
        return 0;
    }
    return integrate(s, n_sub, setpoint, velocity_mode, fext, fp,
                     stop_at_limit ? P(LIMIT) : (double)INFINITY);
}

/* CartPendulum.set_state (same values: the servo references reset to the motion) */
static void set_state(hil_sim_t *s, double x, double xd, double th1, double th2, double thd1,
                      double thd2)
{
    double stop = P(STOP);
    s->x = x;
    s->xd = xd;
    s->th[0] = th1;
    s->thd[0] = thd1;
    if (s->ip[HIL_SIM_I_N_LINKS] == 2) {
        s->th[1] = th2;
        s->thd[1] = thd2;
    }
    s->v_ref = s->xd;
    s->a_lag = 0.0;
    s->a_eff = 0.0;
    s->contact = s->x >= stop ? 1 : (s->x <= -stop ? -1 : 0);
}

/* CartPendulum.truth: t, x, xd, th1, th2, thd1, thd2, F, a_eff, drive, contact, v_ref, n */
static void truth(const hil_sim_t *s, double *v)
{
    int two = s->ip[HIL_SIM_I_N_LINKS] == 2;
    v[0] = (double)s->n_sub * P(H);
    v[1] = s->x;
    v[2] = s->xd;
    v[3] = s->th[0];
    v[4] = two ? s->th[1] : 0.0;
    v[5] = s->thd[0];
    v[6] = two ? s->thd[1] : 0.0;
    v[7] = s->drive ? drive_force(s, s->a_eff, s->v_ref, s->xd) : 0.0;
    v[8] = s->a_eff;
    v[9] = s->drive ? 1.0 : 0.0;
    v[10] = (double)s->contact;
    v[11] = s->v_ref;
    v[12] = (double)s->ip[HIL_SIM_I_N_LINKS];
}

/* CartPendulum.encoder_counts, the noise drawn in advance by the caller. */
static void encoder_counts(hil_sim_t *s, int32_t counts[HIL_AXIS_COUNT])
{
    double positions[3];
    int64_t n_pos = 1 + s->ip[HIL_SIM_I_N_LINKS];
    int64_t axis;
    positions[0] = s->x;
    positions[1] = s->th[0];
    positions[2] = s->th[1];
    for (axis = 0; axis < HIL_AXIS_COUNT; axis++) {
        counts[axis] = 0;
    }
    for (axis = 0; axis < s->ip[HIL_SIM_I_N_ENCODERS] && axis < HIL_AXIS_COUNT; axis++) {
        double value, noise;
        int64_t q;
        if (axis >= n_pos) {
            break;
        }
        value = positions[axis] * s->p[HIL_SIM_P_ENC_CPU0 + axis];
        noise = s->p[HIL_SIM_P_ENC_NOISE0 + axis];
        if (noise > 0.0) {
            double z = 0.0;
            if (s->noise_pos < s->noise_len) {
                z = s->noise[s->noise_pos++];
            } else {
                s->flags |= HIL_SIM_NO_NOISE;
            }
            value += noise * z;
        }
        q = (int64_t)floor(value) + s->ip[HIL_SIM_I_ENC_OFFSET0 + axis];
        counts[axis] = (int32_t)(uint32_t)((uint64_t)q & 0xFFFFFFFFull);
    }
}

/* --- the card's HAL on the plant (sim_backend/c_firmware.py's callbacks) ------------ */

static uint32_t card_now_us(const hil_sim_t *s)
{
    double us = nearbyint((double)(s->ticks - s->boot_tick) * P(US_PER_TICK));
    return (uint32_t)((uint64_t)(int64_t)us & 0xFFFFFFFFull);
}

static uint32_t hal_now_us(void *ctx) { return card_now_us((const hil_sim_t *)ctx); }

static void hal_latch(void *ctx, int32_t counts[HIL_AXIS_COUNT])
{
    hil_sim_t *s = (hil_sim_t *)ctx;
    encoder_counts(s, counts);
    truth(s, s->latch_v);
    s->latched = 1;
}

static uint8_t hal_read_limits(void *ctx)
{
    const hil_sim_t *s = (const hil_sim_t *)ctx;
    double lim = P(LIMIT);
    uint8_t bits = 0u;
    if (s->x <= -lim) {
        bits |= HIL_LIMIT_MIN(0);
    }
    if (s->x >= lim) {
        bits |= HIL_LIMIT_MAX(0);
    }
    return bits;
}

static void hal_drive_enable(void *ctx, uint8_t axis, bool enable)
{
    hil_sim_t *s = (hil_sim_t *)ctx;
    if (axis != 0u) {
        return;
    }
    if (enable && !s->enabled) {
        /* bumpless enable: the servo references reset to the current motion */
        set_state(s, s->x, s->xd, s->th[0], s->th[1], s->thd[0], s->thd[1]);
    }
    s->enabled = enable ? 1 : 0;
}

static void hal_drive_setpoint(void *ctx, uint8_t axis, uint8_t mode, int32_t setpoint_micro)
{
    hil_sim_t *s = (hil_sim_t *)ctx;
    if (axis == 0u) {
        s->setpoint = (double)setpoint_micro * 1e-6;
        s->velocity_mode = mode == HIL_MODE_VELOCITY;
    }
}

static bool hal_send(void *ctx, const hil_frame_t *frame)
{
    hil_sim_t *s = (hil_sim_t *)ctx;
    if (s->n_out >= s->out_cap) {
        s->flags |= HIL_SIM_OVERFLOW;
        return false;
    }
    if (frame->dlc != 8u) {
        s->flags |= HIL_SIM_SHORT;
    }
    s->out[s->n_out++] = *frame;
    return true;
}

static void hal_event(void *ctx, const hil_event_t *event)
{
    hil_sim_t *s = (hil_sim_t *)ctx;
    hil_sim_event_t *e;
    if (s->n_events >= s->ev_cap) {
        s->flags |= HIL_SIM_OVERFLOW;
        return;
    }
    e = &s->events[s->n_events++];
    e->ev = *event;
    e->ticks = s->ticks;
    e->x_m = s->x;
    e->wd_ms = hil_card_watchdog_ms(&s->card);
}

/* --- the scripted operator: sim_backend/operator.py's Hands ------------------------ */

#define OP(name) (s->hands.op[HIL_SIM_OP_##name])
#define OI(name) (s->hands.oi[HIL_SIM_OI_##name])
#define PY_TAU 6.283185307179586 /* math.tau */
#define PY_PI 3.141592653589793  /* math.pi */

static void note(hil_sim_t *s, uint8_t code)
{
    hil_event_t ev;
    memset(&ev, 0, sizeof ev);
    ev.kind = HIL_SIM_EVENT_OPERATOR;
    ev.code = code;
    hal_event(s, &ev);
}

static int64_t min_i64(int64_t a, int64_t b) { return b < a ? b : a; }

/* PoleRaise.torques (reference, target_for) of every link. */
static void raise_torques(const hil_sim_t *s, double t_s, double *tq)
{
    int64_t n = s->ip[HIL_SIM_I_N_LINKS];
    int64_t j;
    double k = OP(RAISE_K), d = OP(RAISE_D);
    for (j = 0; j < n; j++) {
        double g = s->hands.grip[j];
        double target = OP(RAISE_TARGET) + PY_TAU * nearbyint((g - OP(RAISE_TARGET)) / PY_TAU);
        double tau = (t_s - OP(RAISE_T0)) / OP(RAISE_S);
        double ref, rate;
        if (tau <= 0.0) {
            ref = g;
            rate = 0.0;
        } else if (tau >= 1.0) {
            ref = target;
            rate = 0.0;
        } else {
            double span = target - g;
            ref = g + span * 0.5 * (1.0 - cos(PY_PI * tau));
            rate = span * 0.5 * PY_PI * sin(PY_PI * tau) / OP(RAISE_S);
        }
        tq[j] = k * (ref - s->th[j]) + d * (rate - s->thd[j]);
    }
}

/* PoleSwing.torques of every link. */
static void swing_torques(const hil_sim_t *s, double t_s, double *tq)
{
    int64_t n = s->ip[HIL_SIM_I_N_LINKS];
    int64_t j;
    double k = OP(SWING_K), d = OP(SWING_D);
    double tau = py_min(1.0, py_max(0.0, (t_s - OP(SWING_T0)) / OP(SWING_MOVE)));
    double shape = 0.5 * (1.0 - cos(PY_PI * tau));
    double slope = (0.0 < tau && tau < 1.0) ? 0.5 * PY_PI * sin(PY_PI * tau) / OP(SWING_MOVE) : 0.0;
    for (j = 0; j < n; j++) {
        double amp = j == 0 ? OP(SWING_AMP1) : OP(SWING_AMP2);
        double g = s->hands.swing_grip[j];
        tq[j] = k * (g + amp * shape - s->th[j]) + d * (amp * slope - s->thd[j]);
    }
}

/* Hands._on_pole: 1 if the hand holds the links (torques in tq). */
static int on_pole(hil_sim_t *s, int64_t tick, int64_t *n, int enabled, double *tq)
{
    hil_sim_hands_t *hd = &s->hands;
    int64_t start = OI(RAISE_START), release = OI(RAISE_RELEASE);
    if (tick < start) {
        *n = min_i64(*n, start - tick);
        return 0;
    }
    if (enabled && OI(RAISE_HAS_RELEASE_S) && hd->gripped) {
        if (!hd->enabled_seen) {
            hd->enabled_seen = 1;
            hd->enabled_at = tick;
        }
        release = min_i64(release, hd->enabled_at + OI(RAISE_RELEASE_TICKS));
    }
    if (tick >= release || hd->released) {
        if (hd->gripped && !hd->released) {
            hd->released = 1;
            note(s, tick < OI(RAISE_RELEASE) ? HIL_SIM_NOTE_RAISE_RELEASE_DRIVE
                                             : HIL_SIM_NOTE_RAISE_RELEASE_HELD);
        }
        return 0;
    }
    if (!hd->gripped) {
        hd->gripped = 1;
        hd->grip[0] = s->th[0];
        hd->grip[1] = s->th[1];
        note(s, HIL_SIM_NOTE_RAISE_TAKE);
    }
    raise_torques(s, (double)tick * P(H), tq);
    *n = 1;
    return 1;
}

/* Hands._on_cart: the hand's force on the cart, N. */
static double on_cart(hil_sim_t *s, int64_t tick, int64_t *n, int enabled)
{
    hil_sim_hands_t *hd = &s->hands;
    double x = s->x, xd = s->xd;
    double lim = P(LIMIT);
    int lim_min, lim_max;
    int64_t due;
    if (hd->push_side) {
        if (enabled || fabs(x) <= lim - OP(PUSH_CLEAR)) {
            hd->push_side = 0;
            note(s, HIL_SIM_NOTE_CART_RELEASE);
            return 0.0;
        }
        *n = 1;
        return (double)(-hd->push_side) * OP(PUSH_FORCE);
    }
    lim_min = x <= -lim;
    lim_max = x >= lim;
    if (enabled || !(lim_min || lim_max)) {
        hd->resting = 0;
        return 0.0;
    }
    if (fabs(xd) >= OP(PUSH_REST)) {
        hd->resting = 0;
        *n = 1;
        return 0.0;
    }
    if (!hd->resting) {
        hd->resting = 1;
        hd->rest_tick = tick;
    }
    due = hd->rest_tick + OI(PUSH_DELAY_TICKS);
    if (tick < due) {
        *n = min_i64(*n, due - tick);
        return 0.0;
    }
    hd->push_side = lim_max ? 1 : -1;
    hd->resting = 0;
    note(s, lim_max ? HIL_SIM_NOTE_PUSH_MAX : HIL_SIM_NOTE_PUSH_MIN);
    *n = 1;
    return (double)(-hd->push_side) * OP(PUSH_FORCE);
}

/* Hands._on_swing: 1 if the hand holds the links (torques in tq). */
static int on_swing(hil_sim_t *s, int64_t tick, int64_t *n, double *tq)
{
    hil_sim_hands_t *hd = &s->hands;
    int64_t start = OI(SWING_START), release = OI(SWING_RELEASE);
    if (tick < start) {
        *n = min_i64(*n, start - tick);
        return 0;
    }
    if (tick >= release) {
        if (hd->swing_gripped) {
            hd->swing_gripped = 0;
            OI(SWING_RELEASE) = -1; /* done: never again */
            note(s, HIL_SIM_NOTE_SWING_RELEASE);
        }
        return 0;
    }
    if (!hd->swing_gripped) {
        hd->swing_gripped = 1;
        hd->swing_grip[0] = s->th[0];
        hd->swing_grip[1] = s->th[1];
        note(s, HIL_SIM_NOTE_SWING_TAKE);
    }
    swing_torques(s, (double)tick * P(H), tq);
    *n = 1;
    return 1;
}

/* Hands.apply: the link torques (s->tq_on, s->tq) and the cart force of the run from
 * tick, which it may shorten. */
static double hands_apply(hil_sim_t *s, int64_t tick, int64_t *n, int enabled)
{
    double f_cart = 0.0;
    s->tq_on = 0;
    if (OI(RAISE)) {
        s->tq_on = on_pole(s, tick, n, enabled, s->tq);
    }
    if (OI(PUSH)) {
        f_cart = on_cart(s, tick, n, enabled);
    }
    if (OI(SWING) && !s->tq_on) {
        s->tq_on = on_swing(s, tick, n, s->tq);
    }
    return f_cart;
}

/* --- time: CFirmware._advance ----------------------------------------------------- */

static void advance(hil_sim_t *s, int64_t n_ticks)
{
    int64_t n_pulses = s->ip[HIL_SIM_I_N_PULSES];
    while (n_ticks > 0) {
        int64_t tick = s->ticks;
        int64_t n = n_ticks;
        uint32_t due_us = hil_card_us_until_due(&s->card, card_now_us(s));
        int64_t to_due = (int64_t)ceil((double)due_us / P(US_PER_TICK) - 1e-9);
        double f_cart = 0.0, f_pole = 0.0;
        int64_t i, done;
        if (to_due < 1) {
            to_due = 1;
        }
        if (to_due < n) {
            n = to_due;
        }
        for (i = 0; i < n_pulses; i++) {
            int64_t start = s->ip[HIL_SIM_I_PULSE0 + 3 * i];
            int64_t end = s->ip[HIL_SIM_I_PULSE0 + 3 * i + 1];
            int64_t on_pole = s->ip[HIL_SIM_I_PULSE0 + 3 * i + 2];
            if (start <= tick && tick < end) {
                if (on_pole) {
                    f_pole += s->pulse_force[i];
                } else {
                    f_cart += s->pulse_force[i];
                }
                if (end - tick < n) {
                    n = end - tick;
                }
            } else if (tick < start && start - tick < n) {
                n = start - tick;
            }
        }
        s->tq_on = 0;
        if (s->hands.on) {
            f_cart += hands_apply(s, tick, &n, s->enabled);
        }
        done = step_substeps(s, n, s->setpoint, s->velocity_mode, s->enabled, f_cart, f_pole,
                             s->enabled);
        s->ticks += done;
        n_ticks -= done;
        hil_card_poll(&s->card);
    }
}

/* --- public ----------------------------------------------------------------------- */

static int result(hil_sim_t *s)
{
    int r = (int)s->n_out | s->flags;
    if (s->n_events) {
        r |= HIL_SIM_EVENTS;
    }
    if (s->noise_len != 0u && s->noise_len - s->noise_pos < 4u) {
        r |= HIL_SIM_NOISE_LOW;
    }
    return r;
}

static void begin(hil_sim_t *s)
{
    s->n_out = 0u;
    s->n_events = 0u;
    s->flags = 0;
}

size_t hil_sim_sizeof(void) { return sizeof(hil_sim_t); }

static int boot(hil_sim_t *s, const hil_card_config_t *cfg)
{
    int rc = hil_card_init(&s->card, &s->hal, cfg);
    if (rc != HIL_OK) {
        return rc;
    }
    hil_card_start(&s->card);
    return HIL_OK;
}

int hil_sim_init(hil_sim_t *s, const double *p, const int64_t *ip, const double *pulse_force,
                 const hil_card_config_t *cfg, hil_frame_t *out, uint32_t out_cap,
                 hil_sim_event_t *events, uint32_t ev_cap, double *noise, uint32_t noise_len)
{
    int64_t i;
    memset(s, 0, sizeof *s);
    memcpy(s->p, p, sizeof s->p);
    memcpy(s->ip, ip, sizeof s->ip);
    if (s->ip[HIL_SIM_I_N_PULSES] < 0 || s->ip[HIL_SIM_I_N_PULSES] > HIL_SIM_MAX_PULSES ||
        (s->ip[HIL_SIM_I_N_LINKS] != 1 && s->ip[HIL_SIM_I_N_LINKS] != 2)) {
        return HIL_ERR_RANGE;
    }
    for (i = 0; i < s->ip[HIL_SIM_I_N_PULSES]; i++) {
        s->pulse_force[i] = pulse_force[i];
    }
    s->out = out;
    s->out_cap = out_cap;
    s->events = events;
    s->ev_cap = ev_cap;
    s->noise = noise;
    s->noise_len = noise_len;
    set_state(s, P(X0), P(XD0), P(TH1), P(TH2), P(THD1), P(THD2));
    s->hal.ctx = s;
    s->hal.now_us = hal_now_us;
    s->hal.latch_encoders = hal_latch;
    s->hal.read_limits = hal_read_limits;
    s->hal.drive_enable = hal_drive_enable;
    s->hal.drive_setpoint = hal_drive_setpoint;
    s->hal.send = hal_send;
    s->hal.event = hal_event;
    return boot(s, cfg);
}

static void rx_one(hil_sim_t *s, const hil_frame_t *frame, int64_t target_ticks)
{
    if (!s->ip[HIL_SIM_I_LOCKSTEP]) {
        if (target_ticks > s->ticks) {
            advance(s, target_ticks - s->ticks);
        }
    } else if (frame->id == (uint16_t)(HIL_FN_SYNC << 4 | s->card.cfg.node_id) &&
               frame->dlc == 2u) {
        /* Lockstep (PROTOCOL.md §5): the Sync moves time one period, then latches. */
        if (s->synced) {
            advance(s, s->ip[HIL_SIM_I_TICKS_PER_PERIOD]);
        }
        s->synced = 1;
    }
    s->latched = 0;
    hil_card_rx(&s->card, frame);
    if (s->latched) {
        /* CFirmware.handle: the truth history, an OrderedDict with move_to_end */
        uint16_t seq = (uint16_t)(frame->data[0] | frame->data[1] << 8);
        uint32_t i, j;
        for (i = 0; i < s->hist_len; i++) {
            if (s->hist[i].seq == seq) {
                for (j = i; j + 1 < s->hist_len; j++) {
                    s->hist[j] = s->hist[j + 1];
                }
                s->hist_len--;
                break;
            }
        }
        if (s->hist_len == HIL_SIM_TRUTH_HISTORY) {
            memmove(&s->hist[0], &s->hist[1], sizeof s->hist[0] * (HIL_SIM_TRUTH_HISTORY - 1));
            s->hist_len--;
        }
        s->hist[s->hist_len].seq = seq;
        memcpy(s->hist[s->hist_len].v, s->latch_v, sizeof s->latch_v);
        s->hist_len++;
        if (s->last != NULL) {
            memcpy(s->last, s->latch_v, sizeof s->latch_v);
            s->last[HIL_SIM_TRUTH_LEN] = (double)seq;
        }
    }
}

int hil_sim_rx(hil_sim_t *s, const hil_frame_t *frame, int64_t target_ticks)
{
    begin(s);
    rx_one(s, frame, target_ticks);
    return result(s);
}

void hil_sim_set_buffers(hil_sim_t *s, const hil_frame_t *in, uint32_t cap, double *last)
{
    s->in = in;
    s->in_cap = cap;
    s->last = last;
    if (last != NULL) {
        last[HIL_SIM_TRUTH_LEN] = -1.0;
    }
}

int hil_sim_rx_batch(hil_sim_t *s, uint32_t n, int64_t target_ticks)
{
    uint32_t i;
    begin(s);
    for (i = 0; i < n && i < s->in_cap; i++) {
        rx_one(s, &s->in[i], target_ticks);
    }
    return result(s);
}

int hil_sim_rx_pending(hil_sim_t *s)
{
    uint32_t i;
    begin(s);
    for (i = 0; i < s->in_cap && s->in[i].id != HIL_SIM_END_ID; i++) {
        rx_one(s, &s->in[i], -1);
    }
    return result(s);
}

int hil_sim_advance_to(hil_sim_t *s, int64_t target_ticks)
{
    begin(s);
    if (target_ticks > s->ticks) {
        advance(s, target_ticks - s->ticks);
    }
    return result(s);
}

int hil_sim_reboot(hil_sim_t *s, uint8_t boot_counter)
{
    hil_card_config_t cfg = s->card.cfg;
    int rc;
    begin(s);
    cfg.boot_counter = boot_counter;
    s->boot_tick = s->ticks;
    rc = boot(s, &cfg);
    return rc != HIL_OK ? rc : result(s);
}

int hil_sim_fault(hil_sim_t *s, uint8_t axis, uint8_t code, int *rc)
{
    begin(s);
    *rc = hil_card_fault(&s->card, axis, code);
    return result(s);
}

uint32_t hil_sim_noise_compact(hil_sim_t *s)
{
    uint32_t left = s->noise_len - s->noise_pos;
    if (left && s->noise_pos) {
        memmove(s->noise, s->noise + s->noise_pos, sizeof(double) * left);
    }
    s->noise_pos = 0u;
    return left;
}

void hil_sim_set_operator(hil_sim_t *s, const double *op, const int64_t *oi)
{
    memset(&s->hands, 0, sizeof s->hands);
    memcpy(s->hands.op, op, sizeof s->hands.op);
    memcpy(s->hands.oi, oi, sizeof s->hands.oi);
    s->hands.on = 1;
}

hil_card_t *hil_sim_card(hil_sim_t *s) { return &s->card; }

int64_t hil_sim_ticks(const hil_sim_t *s) { return s->ticks; }

int hil_sim_enabled(const hil_sim_t *s) { return s->enabled; }

uint32_t hil_sim_n_events(const hil_sim_t *s) { return s->n_events; }

int hil_sim_rx_raw(hil_sim_t *s, uint16_t id, uint8_t dlc, const uint8_t *data, uint32_t len,
                   int64_t target_ticks)
{
    hil_frame_t f;
    memset(&f, 0, sizeof f);
    f.id = id;
    f.dlc = dlc;
    if (data != NULL) {
        memcpy(f.data, data, len < HIL_MAX_DLC ? len : HIL_MAX_DLC);
    }
    return hil_sim_rx(s, &f, target_ticks);
}

void hil_sim_truth(const hil_sim_t *s, double *out) { truth(s, out); }

int hil_sim_truth_for(const hil_sim_t *s, uint16_t seq, double *out)
{
    uint32_t i = s->hist_len;
    while (i > 0u) {
        i--;
        if (s->hist[i].seq == seq) {
            memcpy(out, s->hist[i].v, sizeof s->hist[i].v);
            return 1;
        }
    }
    return 0;
}

void hil_sim_state(const hil_sim_t *s, double *out)
{
    out[0] = (double)s->n_sub;
    out[1] = s->x;
    out[2] = s->xd;
    out[3] = s->th[0];
    out[4] = s->th[1];
    out[5] = s->thd[0];
    out[6] = s->thd[1];
    out[7] = s->a_lag;
    out[8] = s->a_eff;
    out[9] = s->v_ref;
    out[10] = (double)s->drive;
    out[11] = (double)s->contact;
    out[12] = (double)s->ticks;
}

void hil_sim_set_state(hil_sim_t *s, double x, double xd, double th1, double th2, double thd1,
                       double thd2)
{
    set_state(s, x, xd, th1, th2, thd1, thd2);
}
