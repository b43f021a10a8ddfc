"""The PIL card's chain process (sim_backend.pil_chain): its reports, what it does when
its parent does not read them, and what the parent does when the chain dies.

The report's drop rule runs on the chain's own loop object with pipes and a socket pair
standing in for QEMU (no QEMU needed); the chain's death needs the image (skips where
QEMU or arm-none-eabi-gcc is missing, as tests/sim_backend/test_pil_card.py).
"""

from __future__ import annotations

import contextlib
import marshal
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Iterator

import pytest

from firmware_protocol import encode
from firmware_protocol import messages as m
from firmware_protocol.serial_framing import encode_frame
from sim_backend import pil_chain
from sim_backend.pil_card import PilCard, PilChainError
from sim_backend.pty_link import open_pty
from tests.sim_backend.sim_fixtures import make_params

needs_qemu = pytest.mark.skipif(
    shutil.which("qemu-system-arm") is None or shutil.which("arm-none-eabi-gcc") is None,
    reason="needs qemu-system-arm and arm-none-eabi-gcc (apt-get install qemu-system-arm "
    "gcc-arm-none-eabi; .ci/run does)",
)


@pytest.fixture
def chain() -> Iterator[tuple[pil_chain._Chain, int, socket.socket]]:
    """A chain loop object on stand-ins: (chain, the report pipe's read end, QEMU's end
    of the card socket)."""
    ctl_r, ctl_w = os.pipe()
    out_r, out_w = os.pipe()
    rx_r, rx_w = os.pipe()
    tx_r, tx_w = os.pipe()
    qemu, card = socket.socketpair()
    pty = open_pty()
    cfg = {
        "params": make_params(),
        "seed": 0,
        "initial_angle_rad": 0.0,
        "hold": True,
        "node_id": 1,
        "tap": True,
        "trace": False,
    }
    fds = [ctl_r, out_w, card.detach(), rx_r, tx_w, pty.master_fd, pty.slave_fd]
    c = pil_chain._Chain(cfg, fds)
    yield c, out_r, qemu
    c.sock.close()
    qemu.close()
    pty.close()
    for fd in (ctl_r, ctl_w, out_r, out_w, rx_r, rx_w, tx_r, tx_w):
        os.close(fd)


class _Reports:
    """The parent's end of the report pipe, read as far as it goes (non-blocking)."""

    def __init__(self, fd: int) -> None:
        os.set_blocking(fd, False)
        self.fd = fd
        self.buf = b""

    def read(self) -> list[tuple[object, ...]]:
        try:
            while chunk := os.read(self.fd, 1 << 16):
                self.buf += chunk
        except BlockingIOError:
            pass
        out: list[tuple[object, ...]] = []
        while len(self.buf) >= 4:
            n = int.from_bytes(self.buf[:4], "little")
            if len(self.buf) < 4 + n:
                break
            out += marshal.loads(self.buf[4 : 4 + n])
            self.buf = self.buf[4 + n :]
        return out


def test_a_parent_that_does_not_read_loses_records_counted_never_events(
    chain: tuple[pil_chain._Chain, int, socket.socket],
) -> None:
    c, out_r, _ = chain
    frame = (pil_chain.R_FRAME, "tx", 0.0, 0x141, bytes(8))
    t = 0.0
    # far more than the pipe and the chain's buffer hold: nobody reads meanwhile
    while len(c.out_buf) <= pil_chain.OUT_MAX:
        for _ in range(1000):
            c.put(frame)
        t += 1.0
        c.flush(t)
    assert c.log_dropped == 0
    for _ in range(10):
        c.put(frame)
    c.put((pil_chain.R_EVENT, 1.0, "watchdog", "axis 0: WATCHDOG latched"))
    c.flush(t + 1.0)  # never blocks, whatever the parent does
    assert c.log_dropped == 10  # the frames, not the event
    reports = _Reports(out_r)
    got = reports.read()
    while c.out_buf or c.dirty or reports.buf:  # the parent reads again
        c.flush(t + 2.0)
        got += reports.read()
    assert got.count(frame) == len([r for r in got if r[0] == pil_chain.R_FRAME])
    events = [r for r in got if r[0] == pil_chain.R_EVENT]
    assert events == [(pil_chain.R_EVENT, 1.0, "watchdog", "axis 0: WATCHDOG latched")]
    statuses = [r[1] for r in got if r[0] == pil_chain.R_STATUS]
    assert statuses[-1]["log_dropped"] == c.log_dropped >= 10  # the count reaches the parent


@needs_qemu
def test_the_chain_makes_no_garbage_cycles_and_drops_nothing_for_a_reading_host() -> None:
    """The chain runs with the collector disabled (a generation-1 collection a second
    after a Sync's answer): over 3 s of a host's cycle it must find nothing to free."""
    frames: list[int] = []
    with PilCard(
        make_params(), node_id=1, hold=True, tap=lambda d, t, a, b: frames.append(a)
    ) as card:
        card.start()
        assert card.wait_started(20.0)
        fd = os.open(card.pty_path, os.O_RDWR | os.O_NOCTTY | os.O_NONBLOCK)
        try:
            os.write(fd, encode_frame(*encode(m.AxisEnable(0x01, True), 1)))
            for k in range(600):
                os.write(fd, encode_frame(*encode(m.Sync(k), 1)))
                time.sleep(0.005)
                with contextlib.suppress(BlockingIOError):
                    os.read(fd, 4096)
                os.write(
                    fd, encode_frame(*encode(m.Command(k, 0, m.CommandMode.ACCELERATION, 0), 1))
                )
        finally:
            os.close(fd)
        assert card.plant.truth_for(599) is not None
        status = card.plant.chain_status
    assert status["gc_runs"] >= 1, status
    assert status["gc_collected"] == 0, status
    assert status["log_dropped"] == 0 and status["tx_dropped"] == 0, status
    assert frames.count(0x021) == 600  # every Sync reported to the parent's tap


@needs_qemu
def test_a_dead_chain_is_an_error_and_the_card_stops() -> None:
    with PilCard(make_params(), node_id=1, hold=True) as card:
        card.start()
        assert card.wait_started(20.0)
        assert card.running and card.chain_pid is not None
        os.kill(card.chain_pid, signal.SIGKILL)
        deadline = time.monotonic() + 10.0
        while card.error is None and time.monotonic() < deadline:
            time.sleep(0.02)
        assert isinstance(card.error, PilChainError), card.error
        assert "exited" in str(card.error)
        assert not card.running
        assert card.plant.truth_for(12345) is None  # no wait on a dead chain
    assert card.pid is None or not card.running


def _run_die_with_parent(parent_pid: str) -> int:
    code = (
        "import sys; from sim_backend.pil_chain import die_with_parent; "
        "die_with_parent(int(sys.argv[1])); sys.exit(7)"
    )
    return subprocess.run([sys.executable, "-c", code, parent_pid], timeout=60).returncode


def test_die_with_parent_exits_at_once_where_the_parent_is_already_gone() -> None:
    # The chain and QEMU (its preexec_fn) both call it: a child whose parent is not the
    # pid it was given (the parent died before the prctl) must not live on as an orphan.
    assert _run_die_with_parent(str(os.getpid())) == 7  # the parent is there: it returns
    assert _run_die_with_parent("1") == 1  # another parent: it exits at once
