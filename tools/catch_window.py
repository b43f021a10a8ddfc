"""Where ``hil run --start catch`` hands over, on both presets (lockstep, deterministic).

For each rig: a catch run on the simulated rig with the scripted raise, and from its log
the state at the handover, the largest |u| the balancing controller commanded in its
first second (against ``[safety] u_max_mps2``) and the largest |x| of the run. The
figures of docs/lab.md's capture window come from here::

    python tools/catch_window.py
"""

from __future__ import annotations

import sys
import tempfile
from pathlib import Path

import hil.run.runner as runner
from hil.control.start import CaptureWindow, StartSequence
from hil.run.runner import RunOptions, run_once
from hil.runlog.mcap_read import read_run

#: The window before issue #26 (angles only), for comparison.
ANGLES_ONLY = CaptureWindow(theta_rad=0.1, thetadot_radps=1.5, xdot_mps=1e9)


def measure(
    rig: str, window: CaptureWindow | None = None, duration_s: float = 15.0
) -> dict[str, float | str]:
    """One catch run of the preset ``rig`` (with ``window``; None: the one ``hil run``
    uses): the handover and the first commands."""
    if window is not None:
        runner.start_sequence = lambda opts, r: StartSequence(  # type: ignore[assignment]
            opts.start, r.period_s, r.n_outputs, window=window
        )
    with tempfile.TemporaryDirectory() as tmp:
        log = Path(tmp) / "catch.mcap"
        res = run_once(
            RunOptions(rig=rig, start="catch", lockstep=True, duration_s=duration_s, log_path=log)
        )
        run = read_run(log)
        events = run.topic("/events")
        handover = next(e for e in events if e["message"].startswith("balance: caught"))
        t0 = handover["t"]
        first = [m for m in run.topic("/command") if t0 <= m["t"] < t0 + 1.0]
        fb = run.topic("/feedback")
        u_max = res.rig.safety.u_max_mps2 if res.rig is not None else float("nan")
        return {
            "rig": rig,
            "stop": str(res.summary.stop_kind),
            "handover_t_s": t0,
            "handover": handover["message"],
            "max_u_first_1s": max(abs(m["u"]) for m in first),
            "u_max": u_max,
            "max_x_m": max(abs(m["y"][0]) for m in fb),
        }


def main() -> int:
    real = runner.start_sequence
    for name, window in (("angles only (before)", ANGLES_ONLY), ("hil run's window", None)):
        print(name)
        for rig in ("single", "double"):
            runner.start_sequence = real
            r = measure(rig, window)
            print(
                f"  {r['rig']:7s} stop {r['stop']}: handover at {r['handover_t_s']:.3f} s, "
                f"max |u| in the first 1 s {r['max_u_first_1s']:.2f} of {r['u_max']:g} m/s^2, "
                f"max |x| {r['max_x_m']:.4f} m\n          {r['handover']}"
            )
    return 0


if __name__ == "__main__":
    sys.exit(main())
