"""A real ``hil run`` killed with SIGKILL once its log has grown: the log a crash leaves."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from collections.abc import Sequence
from pathlib import Path

import pytest

HIL = (sys.executable, "-m", "hil.cli")


def run_and_kill(
    args: Sequence[str], log: Path, *, min_bytes: int, hang_guard_s: float = 60.0
) -> None:
    """Start ``hil run ARGS --log LOG`` in LOG's directory, SIGKILL it once LOG holds
    more than ``min_bytes``, and reap it. No timing is asserted: ``hang_guard_s`` only
    ends a run that never writes.

    Skips on Windows (SIGKILL is POSIX); fails if the run ends or writes nothing first.
    """
    if sys.platform == "win32":
        pytest.skip("SIGKILL is POSIX")
    proc = subprocess.Popen(
        [*HIL, "run", *args, "--log", str(log)],
        cwd=log.parent,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
    )
    try:
        deadline = time.monotonic() + hang_guard_s
        while not (log.exists() and log.stat().st_size > min_bytes):
            assert proc.poll() is None, proc.stderr.read() if proc.stderr else ""
            assert time.monotonic() < deadline, "the run wrote no log"
            time.sleep(0.05)
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(timeout=30)
        if proc.stderr is not None:
            proc.stderr.close()
    assert proc.returncode == -signal.SIGKILL
