"""Synthetic run logs for the run-log tests (no stack needed).

:func:`write_synthetic_run` is a closed loop of the rig's nominal *linear* model with the
same command path as hil.control.loop (check_outputs → estimator → controller →
SafetyMonitor.limit) written in the run's log format; :func:`rewrite_run` copies a log
with edited payloads.
"""

from __future__ import annotations

import json
import tomllib
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from firmware_protocol import CommandMode, encode
from firmware_protocol import messages as m
from hil.control.controllers.base import Controller, Measurement
from hil.control.design import build_controller, lqr_design
from hil.control.estimator import BackwardDifference
from hil.control.safety import SafetyMonitor
from hil.errors import SafetyStop
from hil.rig.config import RigConfig, parse_rig
from hil.runlog.mcap_read import read_run
from hil.runlog.recording import McapRecorder
from tests.hil.rig_fixtures import MINIMAL_SINGLE

PERIOD_NS = 5_000_000


def unit_rig() -> RigConfig:
    """The unit-test single rig (period 5 ms, u_max 8 m/s^2, theta_max 0.5 rad)."""
    return parse_rig(tomllib.loads(MINIMAL_SINGLE), "unit-test")


def write_synthetic_run(
    path: Path,
    *,
    controller: Controller | None = None,
    n_cycles: int = 200,
    theta0_rad: float = 0.05,
    rig: RigConfig | None = None,
    chunk_size_bytes: int = 1024 * 1024,
    timing: Callable[[int], tuple[float, float]] | None = None,
) -> Path:
    """A closed-loop run of ``controller`` on the rig's linear nominal model, logged as
    hil.control.loop/hil.run.runner log it (lockstep time base: log time = k * T)."""
    rig = rig or unit_rig()
    ctrl = controller if controller is not None else build_controller("lqr", rig)
    design = lqr_design(rig)
    ad = np.asarray(design.Ad)
    bd = np.asarray(design.Bd).ravel()
    counts_per_unit = [e.counts_per_unit for e in rig.encoders[: rig.n_outputs]]
    est = BackwardDifference(rig.period_s, rig.n_outputs)
    safety = SafetyMonitor(rig)
    state = np.zeros(rig.n_states)
    state[2] = theta0_rad
    ctrl.reset()
    meta = {
        "rig": json.dumps(rig.to_dict()),
        "controller": json.dumps(ctrl.describe()),
        "backend": "vcan",  # not JSON-encoded, as early runner versions stored it
        "backend_description": "synthetic linear model",
        "lockstep": json.dumps(True),
        "duration_s": json.dumps(n_cycles * rig.period_s),
        "seed": json.dumps(0),
        "period_s": json.dumps(rig.period_s),
        "outputs": json.dumps(list(rig.output_names)),
        "estimator": json.dumps({"kind": "backward_difference", "history_init": "first-sample"}),
        "git_revision": "",
    }
    with McapRecorder(path, chunk_size_bytes=chunk_size_bytes) as rec:
        rec.metadata("run", meta)
        rec.write("/events", 0, {"t": 0.0, "kind": "handshake", "message": "synthetic"})
        rec.write("/events", 0, {"t": 0.0, "kind": "enabled", "message": "drive enabled"})
        k = 0
        try:
            for k in range(n_cycles):
                t_s = k * rig.period_s
                ns = k * PERIOD_NS
                counts = [round(state[2 * j] * c) for j, c in enumerate(counts_per_unit)]
                y = [n / c for n, c in zip(counts, counts_per_unit, strict=True)]
                rec.write(
                    "/feedback",
                    ns,
                    {
                        "k": k,
                        "t": t_s,
                        "seq": k & 0xFFFF,
                        "card_time_s": t_s,
                        "counts": counts,
                        "y": y,
                    },
                )
                safety.check_outputs(y)
                y_arr = np.asarray(y, dtype=np.float64)
                out = ctrl.step(Measurement(k=k, t_s=t_s, y=y_arr, x_hat=est.update(y_arr)))
                rec.write("/controller", ns, {"k": k, "t": t_s, **out.internals})
                lim = safety.limit(out.u)
                rec.write(
                    "/command",
                    ns,
                    {"k": k, "t": t_s, "u": lim.u, "u_raw": lim.u_raw, "saturated": lim.saturated},
                )
                late_us, compute_us = timing(k) if timing else (0.0, 50.0)
                rec.write("/timing", ns, {"k": k, "late_us": late_us, "compute_us": compute_us})
                tx = [
                    encode(m.Sync(seq=k & 0xFFFF), node_id=1),
                    encode(
                        m.Command(
                            seq=k & 0xFFFF,
                            axis=0,
                            mode=CommandMode.ACCELERATION,
                            setpoint_micro=round(lim.u * 1e6),
                        ),
                        node_id=1,
                    ),
                ]
                rx = [
                    (0x101 + j, int(c).to_bytes(4, "little", signed=True))
                    for j, c in enumerate(counts)
                ]
                rec.write(
                    "/can/rx",
                    ns,
                    {
                        "k": k,
                        "frames": [
                            {"t": t_s + 1e-4 * (j + 1), "id": i, "data": d.hex()}
                            for j, (i, d) in enumerate(rx)
                        ],
                    },
                )
                rec.write(
                    "/can/tx",
                    ns,
                    {
                        "k": k,
                        "frames": [
                            {"t": t_s + 1e-5 * j, "id": i, "data": d.hex()}
                            for j, (i, d) in enumerate(tx)
                        ],
                    },
                )
                state = ad @ state + bd * lim.u
        except SafetyStop as err:
            rec.write(
                "/events",
                k * PERIOD_NS,
                {"t": k * rig.period_s, "kind": err.kind, "message": err.message},
            )
        rec.write(
            "/events",
            k * PERIOD_NS,
            {"t": k * rig.period_s, "kind": "disabled", "message": "drive disabled"},
        )
    return path


def rewrite_run(src: Path, dst: Path, mutate: Callable[[str, dict[str, Any]], None]) -> Path:
    """Copy a run log message by message, letting ``mutate(topic, payload)`` edit payloads."""
    runlog = read_run(src)
    items: list[tuple[int, int, str, dict[str, Any]]] = []
    order = 0
    for topic, msgs in runlog.messages_by_topic.items():
        for msg in msgs:
            payload = {k: v for k, v in msg.items() if k != "log_time_ns"}
            mutate(topic, payload)
            items.append((msg["log_time_ns"], order, topic, payload))
            order += 1
    items.sort(key=lambda it: (it[0], it[1]))
    with McapRecorder(dst) as rec:
        for name, record in runlog.metadata.items():
            rec.metadata(name, record)
        for ns, _o, topic, payload in items:
            rec.write(topic, ns, payload)
    return dst
