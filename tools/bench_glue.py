"""The Python a lockstep cycle runs around the compiled sim and in the control step, this
tree's against another tree's, in one process.

    python tools/bench_glue.py OTHER_TREE [--rounds 9] [--cycles 1000]

On a machine whose load swings (a shared VM), two processes measured one after the other
see different machines; this tool measures both versions in one process, round after
round, and takes the minimum. ``OTHER_TREE``'s copies of the modules measured are loaded
under other names (``glue_other_*``) beside this tree's; everything they import is this
tree's (the compiled sim's library too), so the figures are the difference of those
modules alone:

* **sim**: ``sim_backend/c_sim.py`` + ``sim_backend/can_node.py`` — the compiled sim on a
  SimCanNode at one end of a python-can virtual bus, the other end sending a cycle's Sync
  and Command as ``can.Message`` objects and taking the card's frames, and the truth's
  dict (the virtual bus's cost is most of it, and falls on both trees alike);
* **pidnnc**: ``hil/control/controllers/pidnnc.py`` (with ``pidnnc_sums.py`` where a tree
  has it) — the rig presets' PIDNNC (P and D, fixed η, first-sample history) stepped on
  a random walk of outputs, the interval 1, 2 or 1.5 periods now and then;
* **estimator**, **safety**: ``hil/control/estimator.py``, ``hil/control/safety.py`` —
  the backward difference's update and ``card_periods`` + ``check_feedback`` +
  ``limit``, on the inputs a 3 s lockstep run of the rig gave them (recorded first).

Each round runs every variant of both versions in turn; a version's result must equal
the other's (frames, outputs and internals, estimates, verdicts), else the tool stops.
Prints µs a cycle, the minimum and the median of the rounds, and new/other. Prints only.
"""

from __future__ import annotations

import argparse
import importlib.util
import statistics
import struct
import sys
import time
from collections.abc import Callable
from pathlib import Path
from types import ModuleType
from typing import Any

import can
import numpy as np

from firmware_protocol import encode
from firmware_protocol import messages as m
from hil.control.controllers.base import measurement
from hil.control.controllers.lqr import pidnnc_initial_weights
from hil.control.design import build_controller, gains_for
from hil.control.loop import ControlLoop
from hil.rig.backends import open_backend, sim_params
from hil.rig.config import load_rig
from hil.run.runner import RunOptions, configured_rig

RIGS = ("single", "double")


def _load(tree: Path, rel: str, name: str) -> ModuleType:
    spec = importlib.util.spec_from_file_location(name, tree / rel)
    if spec is None or spec.loader is None:
        raise SystemExit(f"cannot load {tree / rel}")
    mod = importlib.util.module_from_spec(spec)
    sys.modules[name] = mod
    spec.loader.exec_module(mod)
    return mod


def _other(tree: Path) -> dict[str, ModuleType]:
    """The other tree's modules (its pidnnc imports its own pidnnc_sums where it has one)."""
    out = {
        "c_sim": _load(tree, "sim_backend/c_sim.py", "glue_other_c_sim"),
        "can_node": _load(tree, "sim_backend/can_node.py", "glue_other_can_node"),
        "estimator": _load(tree, "hil/control/estimator.py", "glue_other_estimator"),
        "safety": _load(tree, "hil/control/safety.py", "glue_other_safety"),
    }
    sums = tree / "hil/control/controllers/pidnnc_sums.py"
    source = (tree / "hil/control/controllers/pidnnc.py").read_text(encoding="utf-8")
    if sums.exists():
        _load(tree, "hil/control/controllers/pidnnc_sums.py", "glue_other_pidnnc_sums")
        source = source.replace(
            "from hil.control.controllers import pidnnc_sums",
            "import glue_other_pidnnc_sums as pidnnc_sums",
        )
    mod = ModuleType("glue_other_pidnnc")
    mod.__file__ = str(tree / "hil/control/controllers/pidnnc.py")
    sys.modules[mod.__name__] = mod
    exec(compile(source, mod.__file__, "exec"), mod.__dict__)
    out["pidnnc"] = mod
    return out


def _this() -> dict[str, ModuleType]:
    import hil.control.controllers.pidnnc as pidnnc
    import hil.control.estimator as estimator
    import hil.control.safety as safety
    import sim_backend.c_sim as c_sim
    import sim_backend.can_node as can_node

    return {
        "c_sim": c_sim,
        "can_node": can_node,
        "estimator": estimator,
        "safety": safety,
        "pidnnc": pidnnc,
    }


def _message(frame: tuple[int, bytes]) -> can.Message:
    return can.Message(arbitration_id=frame[0], data=frame[1], is_extended_id=False)


def sim_round(mods: dict[str, ModuleType], rig: str, cycles: int) -> tuple[float, Any]:
    fw = mods["c_sim"].CSim(sim_params(load_rig(rig)), initial_angle_rad=0.05)
    # python-can's virtual bus for both trees' SimCanNode (the in-process link of
    # drivers.local_bus carries tuples since issue #24 and is SimLinkNode's): the bus's
    # cost falls on both alike
    channel = f"bench-glue-{id(fw)}"
    host = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
    sim_end = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
    node = mods["can_node"].SimCanNode(sim_end, fw)
    try:
        for frame in (encode(m.SetWatchdog(60_000), 1), encode(m.AxisEnable(1, 1), 1)):
            host.send(_message(frame))
            node.poll()
        while host.recv(0.0) is not None:
            pass
        syncs = [_message(encode(m.Sync(k & 0xFFFF), 1)) for k in range(cycles)]
        mode = m.CommandMode.ACCELERATION
        commands = [
            _message(encode(m.Command(k & 0xFFFF, 0, mode, 1000 * (k % 7 - 3)), 1))
            for k in range(cycles)
        ]
        got: list[Any] = []
        truths = []
        send, poll, recv = host.send, node.poll, host.recv
        t0 = time.thread_time()
        for k in range(cycles):
            send(syncs[k])
            poll()
            while (msg := recv(0.0)) is not None:
                got.append(msg)
            send(commands[k])
            poll()
            truths.append(node.truth_dict_for(k))
        dt = time.thread_time() - t0
    finally:
        node.close()
        host.shutdown()
        sim_end.shutdown()
    return dt / cycles * 1e6, ([(g.arbitration_id, bytes(g.data)) for g in got], truths)


def _bits(v: Any) -> Any:
    if isinstance(v, float):
        return struct.pack("<d", v)
    if isinstance(v, list | tuple):
        return [_bits(x) for x in v]
    if isinstance(v, dict):
        return {k: _bits(x) for k, x in v.items()}
    return (type(v).__name__, v)


def pidnnc_inputs(rig: str, cycles: int) -> tuple[Any, list[Any]]:
    rig_cfg = load_rig(rig)
    s = rig_cfg.n_outputs
    rng = np.random.default_rng(0)
    ys = np.cumsum(0.002 * rng.standard_normal((cycles, s)), axis=0)
    periods = [1 if rng.random() < 0.9 else (2 if rng.random() < 0.5 else 1.5) for _ in ys]
    ms = [measurement(k, k * 0.005, ys[k], np.zeros(2 * s), periods[k]) for k in range(cycles)]
    weights = pidnnc_initial_weights(gains_for(rig_cfg, "designed"), rig_cfg.period_s)
    kw = dict(period_s=rig_cfg.period_s, nodes="PD", eta=1e-3, history_init="first-sample")
    return {**kw, **weights}, ms


def pidnnc_round(mods: dict[str, ModuleType], inputs: Any) -> tuple[float, Any]:
    kw, ms = inputs
    mod = mods["pidnnc"]
    ctl = mod.Pidnnc(mod.PidnncConfig(**kw))
    step = ctl.step
    outs = []
    t0 = time.thread_time()
    for meas in ms:
        outs.append(step(meas))
    dt = time.thread_time() - t0
    # (without the k and t a newer PIDNNC's internals begin with: the step's own results)
    got = [[o.u, {n: v for n, v in o.internals.items() if n not in ("k", "t")}] for o in outs]
    return dt / len(ms) * 1e6, _bits(got)


def run_inputs(rig: str) -> tuple[Any, list[tuple[str, tuple[Any, ...]]], tuple[Any, bool], Any]:
    """What a 3 s lockstep run handed its safety monitor and estimator, in order."""
    opts = RunOptions(backend="vcan", rig=rig, lockstep=True, duration_s=3.0)
    rig_cfg = configured_rig(opts)
    ctl = build_controller(opts.controller, rig_cfg, gains=opts.gains)
    backend = open_backend(opts.backend, rig_cfg, lockstep=True, seed=opts.seed)
    calls: list[tuple[str, tuple[Any, ...]]] = []
    try:
        loop = ControlLoop(backend.card, ctl, rig_cfg, lockstep=True)
        safety, est = loop.safety, loop.estimator
        for name in ("card_periods", "check_feedback", "limit"):
            _record(safety, name, calls, copy_first=False)
        _record(est, "update", calls, copy_first=True)
        if hasattr(est, "update_floats"):  # the loop's path for a controller taking floats
            _record(est, "update_floats", calls, copy_first=True, as_name="update")
        loop.run(3.0)
        armed = (safety._boot_counter, safety._expect_enabled)
    finally:
        backend.close()
    return rig_cfg, calls, armed, est.describe()


def _record(
    obj: Any, name: str, calls: list[Any], *, copy_first: bool, as_name: str | None = None
) -> None:
    """Record ``obj.name``'s calls as ``as_name``'s (an ``update_floats`` call as the
    ``update`` of the same sample, as an array: both trees have ``update``)."""
    fn: Callable[..., Any] = getattr(obj, name)

    def recorded(*args: Any) -> Any:
        first = np.array(args[0], dtype=np.float64) if copy_first else args[0]
        calls.append((as_name or name, (first, *args[1:])))
        return fn(*args)

    setattr(obj, name, recorded)


def checks_round(mods: dict[str, ModuleType], inputs: Any, which: str) -> tuple[float, Any]:
    rig_cfg, calls, armed, desc = inputs
    safety = mods["safety"].SafetyMonitor(rig_cfg)
    safety.arm(*armed)
    est = mods["estimator"].estimator_for_rig(rig_cfg, desc)
    fns = {
        "card_periods": safety.card_periods,
        "check_feedback": safety.check_feedback,
        "limit": safety.limit,
        "update": est.update,
    }
    # The monitor's calls and the estimator's do not depend on each other: each kind's
    # sequence, in the run's order, timed as a whole.
    wanted = ("update",) if which == "estimator" else ("card_periods", "check_feedback", "limit")
    todo = [(fns[name], args) for name, args in calls if name in wanted]
    n = sum(1 for name, _ in calls if name == "update")
    t0 = time.thread_time()
    out = [fn(*args) for fn, args in todo]
    dt = time.thread_time() - t0
    results = [
        (r.dtype.str, r.tobytes())
        if isinstance(r, np.ndarray)
        else (r.u, r.u_raw, r.saturated)
        if hasattr(r, "saturated")
        else r
        for r in out
    ]
    return dt / n * 1e6, results


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("other", type=Path, help="the tree to compare with (e.g. main's)")
    ap.add_argument("--rounds", type=int, default=9)
    ap.add_argument("--cycles", type=int, default=1000)
    args = ap.parse_args(argv)
    versions = {"other": _other(args.other.resolve()), "this": _this()}
    cases: list[tuple[str, Callable[[dict[str, ModuleType]], tuple[float, Any]]]] = []
    for rig in RIGS:
        p_in = pidnnc_inputs(rig, args.cycles)
        r_in = run_inputs(rig)
        cases += [
            (f"{rig}: sim (c_sim + can_node + bus)", lambda v, r=rig: sim_round(v, r, args.cycles)),
            (f"{rig}: pidnnc step", lambda v, i=p_in: pidnnc_round(v, i)),
            (f"{rig}: estimator update", lambda v, i=r_in: checks_round(v, i, "estimator")),
            (f"{rig}: safety (3 calls)", lambda v, i=r_in: checks_round(v, i, "safety")),
        ]
    times: dict[tuple[str, str], list[float]] = {}
    for _ in range(args.rounds):
        for label, case in cases:
            results = {}
            for version, mods in versions.items():
                us, result = case(mods)
                times.setdefault((label, version), []).append(us)
                results[version] = result
            if results["other"] != results["this"]:
                raise SystemExit(f"{label}: the two versions' results differ")
    print(f"{args.rounds} rounds, thread CPU µs a cycle; {args.other} against this tree")
    print("| what | other min / median | this min / median | this ÷ other (min) |")
    print("|---|---|---|---|")
    for label, _case in cases:
        o, t = times[(label, "other")], times[(label, "this")]
        print(
            f"| {label} | {min(o):.2f} / {statistics.median(o):.2f} | "
            f"{min(t):.2f} / {statistics.median(t):.2f} | {min(t) / min(o):.2f} |"
        )
    print("results identical in every round")
    return 0


if __name__ == "__main__":
    sys.exit(main())
