"""The PIDNNC's sums written out for s = 2 and 3 (hil/control/controllers/pidnnc_sums.py)
give the loops' floats bit for bit, and a controller using them the loops' steps."""

from __future__ import annotations

import math
import struct
from typing import Any

import numpy as np
import pytest

from hil.control.controllers import pidnnc_sums
from hil.control.controllers.base import measurement
from hil.control.controllers.lqr import PAPER_K_DOUBLE, PAPER_K_SINGLE, pidnnc_initial_weights
from hil.control.controllers.pidnnc import Pidnnc, PidnncConfig
from hil.errors import SafetyStop

T = 0.005


def bits(v: Any) -> Any:
    """``v`` with every float as its IEEE bits (so -0.0 != 0.0 and NaN == NaN)."""
    if isinstance(v, float):
        return ("f", struct.pack("<d", v))
    if isinstance(v, list | tuple):
        return [bits(x) for x in v]
    if isinstance(v, dict):
        return {k: bits(x) for k, x in v.items()}
    return (type(v).__name__, v)


def config(s: int, nodes: str, **kw: Any) -> PidnncConfig:
    gains = PAPER_K_SINGLE if s == 2 else PAPER_K_DOUBLE
    return PidnncConfig(period_s=T, nodes=nodes, **pidnnc_initial_weights(gains, T), **kw)


def samples(s: int, n: int, seed: int) -> list[Any]:
    rng = np.random.default_rng(seed)
    ys = np.cumsum(0.002 * rng.standard_normal((n, s)), axis=0)
    ys[5] = ys[4]  # Δy = 0 on every output
    ys[9, 0] = ys[8, 0]
    periods = [1, 1, 2, 1, 1.5, 1, 1, 3, 1, 1] * (n // 10 + 1)
    return [measurement(k, k * T, ys[k].copy(), np.zeros(2 * s), periods[k]) for k in range(n)]


@pytest.mark.parametrize("s", [2, 3])
@pytest.mark.parametrize("nodes", ["PD", "PID"])
@pytest.mark.parametrize("history_init", ["first-sample", "paper"])
@pytest.mark.parametrize("eta_mode", ["fixed", "adaptive"])
def test_written_out_sums_are_the_loops(
    s: int, nodes: str, history_init: str, eta_mode: str
) -> None:
    ctl = Pidnnc(
        config(s, nodes, history_init=history_init, eta_mode=eta_mode, eta=1e-3, eta_max=0.5)
    )
    assert ctl._sums is (pidnnc_sums.sums2 if s == 2 else pidnnc_sums.sums3)
    written_update = pidnnc_sums.update2 if s == 2 else pidnnc_sums.update3
    assert ctl._update is written_update
    for m in samples(s, 200, seed=s):
        y = m.y.tolist()
        loop = pidnnc_sums.sums(ctl, y, m.periods, m.x_hat)
        assert bits(ctl._sums(ctl, y, m.periods, m.x_hat)) == bits(loop)
        g = 1e-3 * loop[6]
        assert bits(written_update(ctl, loop[0], g)) == bits(pidnnc_sums.update(ctl, loop[0], g))
        ctl.step(m)  # moves the history and the weights on
    assert ctl.cycles == 200


@pytest.mark.parametrize("s", [2, 3])
def test_a_weight_left_out_of_theorem_1_and_zero_errors(s: int) -> None:
    # |w| < w_eps leaves 1/w out of c_j; e = 0 on every output gives sums of zeros.
    w = [0.5, 1e-12, -2.0][:s]
    cfg = PidnncConfig(period_s=T, nodes="PID", w1=w, w2=w[::-1], w3=w, w_eps=1e-9)
    ctl = Pidnnc(cfg)
    for y in ([0.0] * s, [0.01, -0.02, 0.03][:s], [0.0] * s, [-0.0] * s):
        m = measurement(0, 0.0, np.array(y), np.zeros(2 * s), 1)
        assert bits(ctl._sums(ctl, y, 1, m.x_hat)) == bits(pidnnc_sums.sums(ctl, y, 1, m.x_hat))
        ctl.step(m)


@pytest.mark.parametrize("s", [2, 3])
def test_the_clamp_trips_on_the_same_weight(s: int) -> None:
    w0 = pidnnc_initial_weights(PAPER_K_SINGLE if s == 2 else PAPER_K_DOUBLE, T)
    clamp = max(abs(x) for x in (*w0["w2"], *w0["w3"])) + 1e-3  # the largest may not grow
    loops = Pidnnc(config(s, "PD", eta=-3e4, weight_clamp=clamp))
    loops._sums, loops._update = pidnnc_sums.sums, pidnnc_sums.update
    written = Pidnnc(config(s, "PD", eta=-3e4, weight_clamp=clamp))
    tripped = 0
    for m in samples(s, 100, seed=7):
        outcome = []
        for ctl in (loops, written):
            try:
                out = ctl.step(m)
                outcome.append(bits([out.u, out.internals]))
            except SafetyStop as err:
                outcome.append(str(err))
        assert outcome[0] == outcome[1]
        tripped += isinstance(outcome[0], str)
    assert tripped > 0
    assert loops.weights == written.weights and loops.cycles == written.cycles


def test_other_shapes_keep_the_loops() -> None:
    assert Pidnnc(config(2, "P"))._sums is pidnnc_sums.sums
    assert Pidnnc(config(2, "PD", d_input="velocity_estimate"))._sums is pidnnc_sums.sums
    one = PidnncConfig(period_s=T, nodes="PD", w2=[1.0], w3=[2.0])
    assert Pidnnc(one)._sums is pidnnc_sums.sums and Pidnnc(one)._update is pidnnc_sums.update
    out = Pidnnc(one).step(measurement(0, 0.0, np.array([0.1]), np.zeros(2), 1))
    # the paper's history, e(-1) = w3(-1) = 0: u = w2 e + w3 e, e = -0.1
    assert math.isclose(out.u, -0.1 * 1.0 - 0.1 * 2.0)
