"""A fresh lockstep run gives the same deterministic log content as the committed reference,
bit for bit, on any machine.

Exactness is the point here (issue #20): a preset's designs are committed data
(:mod:`hil.control.design_data`, never python-control's LAPACK of the day), the physics
and the controllers' per-step maths are plain IEEE doubles in a fixed order (no BLAS), so
every environment that pyproject allows gives the same bytes. CI runs this test in the
newest-versions environment and in the oldest (.ci/run), which shows it.

``data/lockstep_reference.json`` was made by the command in its ``"command"`` field (run
from the repository root on main at 18cc483, without the speed work of issue #13; made
again for issue #10's Foxglove shapes, which leave an undefined ``eta_bound`` and
``eta_branch`` out of ``/controller`` and give events a ``level``: with those two
differences put back, the new log's content was bit-identical to the old reference; and
again when ``/controller`` gained ``eta_uncapped`` and ``eta_capped``, issue #15, every
other value unchanged; and again for issue #20, when the presets took the committed
designs: /command and /controller moved by at most 2e-11 relative, the last digits of the
other LAPACK's K, every other topic bit-identical), digested by
:func:`digest`: for every deterministic topic the number of messages, a SHA-256 of their
decoded content and the first and last message in full (to show where a difference is).
The CAN topics are compared by cycle, log time and each frame's id and data; wall-clock
fields (``/timing``'s times, each frame's ``"t"``) are left out.

``data/lockstep_reference_double.json`` and ``data/lockstep_reference_observer.json`` are
the same for the double preset, and for the single one with the Kalman observer
(issue #20).

Regenerate (only for an intended change of behaviour, and say so in the commit)::

    python -m tests.hil.run.test_reference_run
"""

from __future__ import annotations

import hashlib
import json
import sys
from pathlib import Path
from typing import Any

import pytest
from click.testing import CliRunner

from hil.cli.app import cli as cli_main
from hil.runlog.mcap_read import read_run

DATA = Path(__file__).with_name("data")
REFERENCE = DATA / "lockstep_reference.json"
RUN_ARGS = [
    "run",
    "--lockstep",
    "--duration",
    "1",
    "--seed",
    "3",
    "--pulse",
    "0.5,0.05,2",
    "--no-live",
]
#: Each reference file and the command that made it.
REFERENCES = {
    REFERENCE: RUN_ARGS,
    DATA / "lockstep_reference_double.json": [*RUN_ARGS, "--rig", "double"],
    DATA / "lockstep_reference_observer.json": [*RUN_ARGS, "--set", "estimator.kind=observer"],
}
TOPICS = ("/command", "/controller", "/feedback", "/sim/truth", "/sim/events", "/events")


def _canonical(messages: list[Any]) -> tuple[int, str]:
    text = json.dumps(messages, sort_keys=True, separators=(",", ":"))
    return len(messages), hashlib.sha256(text.encode()).hexdigest()


def digest(path: Path) -> dict[str, Any]:
    """The deterministic content of the run log at ``path``, digested per topic."""
    log = read_run(path)
    topics: dict[str, list[Any]] = {t: log.topic(t) for t in TOPICS}
    for topic in ("/can/rx", "/can/tx"):
        topics[topic] = [
            [m["k"], m["log_time_ns"], [[f["id"], f["data"]] for f in m["frames"]]]
            for m in log.topic(topic)
        ]
    topics["/timing (k)"] = [m["k"] for m in log.topic("/timing")]
    out: dict[str, Any] = {}
    for topic, messages in topics.items():
        count, sha = _canonical(messages)
        out[topic] = {
            "count": count,
            "sha256": sha,
            "first": messages[0] if messages else None,
            "last": messages[-1] if messages else None,
        }
    return out


def _run(log_path: Path, args: list[str]) -> None:
    result = CliRunner().invoke(cli_main, [*args, "--log", str(log_path)])
    assert result.exit_code == 0, result.output


@pytest.mark.parametrize("reference_path", list(REFERENCES), ids=lambda p: p.stem)
def test_a_fresh_lockstep_run_matches_the_reference(tmp_path: Path, reference_path: Path) -> None:
    args = REFERENCES[reference_path]
    reference = json.loads(reference_path.read_text())
    assert reference["command"] == "hil " + " ".join(args)
    log_path = tmp_path / "run.mcap"
    _run(log_path, args)
    fresh = digest(log_path)
    assert set(fresh) == set(reference["topics"])
    for topic, expected in reference["topics"].items():
        got = fresh[topic]
        assert got["count"] == expected["count"], topic
        assert got["first"] == expected["first"], topic
        assert got["last"] == expected["last"], topic
        assert got["sha256"] == expected["sha256"], topic
    # and the offline replay reproduces every command of the fresh log
    verify = CliRunner().invoke(cli_main, ["replay", "--verify", str(log_path)])
    assert verify.exit_code == 0, verify.output
    assert verify.output.startswith("OK: 200 cycles")


def _regenerate() -> None:
    import tempfile

    for path, args in REFERENCES.items():
        with tempfile.TemporaryDirectory() as tmp:
            log_path = Path(tmp) / "run.mcap"
            _run(log_path, args)
            data = {"command": "hil " + " ".join(args), "topics": digest(log_path)}
        path.write_text(json.dumps(data, indent=1, sort_keys=True) + "\n")
        print(f"wrote {path}")


if __name__ == "__main__":
    _regenerate()
    sys.exit(0)
