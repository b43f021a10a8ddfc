"""``hil sim --firmware qemu``: the STM32F4 image on QEMU's netduinoplus2 as the card of a
real ``hil run --backend serial:PATH``, two real processes (as test_sim_process's
host-death test for the host builds).

* Without QEMU or the cross compiler: one line, exit 3 (runs everywhere).
* The host SIGKILLed: the emulated card's own watchdog disables the drive, and the sim's
  log (the plant's events) shows it; QEMU does not outlive the sim.
* The 30 s closed loop through the emulated MCU with the default rig and safety settings,
  no trip (issue #21's "done"; strict, a retry only after a trip proven to be a stall of
  this VM, at most 3 attempts: :func:`test_balances_30_s_through_the_emulated_mcu`).
  Real time: every byte the emulated MCU receives still
  takes a turn of QEMU's I/O thread, and the host's window for a Sync's feedback is
  4 ms. Where the system allows it (root, CAP_SYS_NICE) the test and everything it
  starts (QEMU, ``hil sim``, ``hil run``) run under SCHED_FIFO at a low priority,
  :func:`_realtime`: what a lab PC gives a HIL run (``hil run --rt``), and here what
  keeps other sessions' load from descheduling the emulated CPU mid-answer
  (docs/porting.md). Elsewhere the test runs as it is. Either way a machine that cannot
  keep the window (measured first, :func:`_loop_feedback_ms`, the figure in the skip
  reason; at that load the Python simulated card over a pty trips the host's loop-health
  policy too) skips.
"""

from __future__ import annotations

import gc
import itertools
import os
import re
import resource
import select
import shutil
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import pytest

from firmware_protocol import decode, encode
from firmware_protocol import messages as m
from firmware_protocol.errors import ProtocolError
from firmware_protocol.serial_framing import Deframer, encode_frame
from hil.errors import ExitCode
from hil.runlog.contents import logged_frames
from hil.runlog.mcap_read import read_run
from hil.sim.sim_log import SIM_METADATA
from tests.hil.rig_fixtures import LOOP_HEALTH_OFF
from tests.hil.sim.test_sim_process import HIL, REPO, SIM, _kill, _read_live, start_sim, stop_sim
from tests.sim_backend.sim_fixtures import make_params

HAVE_QEMU = shutil.which("qemu-system-arm") is not None and shutil.which("arm-none-eabi-gcc")
needs_qemu = pytest.mark.skipif(
    not HAVE_QEMU,
    reason="needs qemu-system-arm and arm-none-eabi-gcc (apt-get install qemu-system-arm "
    "gcc-arm-none-eabi; .ci/run does)",
)
# The host tolerates late feedback (0.5 s) and the card waits 0.54 s for a Command: these
# runs are about the plumbing and the card's own watchdog, on a loaded machine (as
# RELAXED_SAFETY), within the blind-interval bound (docs/rig-file.md: a 0.05 m soft limit
# and a 2 m/s^2 clamp allow sqrt(2 * 0.31 / 2) = 0.557 s); the loop-health policy is off.
RELAXED = (
    "rail.soft_limit_m=0.05",
    "safety.u_max_mps2=2",
    "safety.feedback_timeout_periods=100",
    "safety.watchdog_ms=540",
    *LOOP_HEALTH_OFF,
)
# The 200 Hz precheck's limit on the 90th percentile of a Sync's feedback, ms, of the
# host's 4 ms window (docs/porting.md has what the machine measured); and it must not
# have missed the window twice in a row, which trips the host. Measured at most twice.
FEEDBACK_P90_MAX_MS = 2.0
PRECHECK_TRIES = 2
# The closed loop's attempts: a retry only after a trip proven to be a stall
# (_proven_stall); the host's window for a Sync's feedback, ms (0.8 T); the host's
# events such a trip may have (the drive disabled by its disable, or an EStop after it).
ATTEMPTS = 3
FEEDBACK_WINDOW_MS = 4.0
STALL_HOST_EVENTS = frozenset(
    {"handshake", "enabled", "feedback_missed", "feedback_timeout", "disabled"}
    | {"disable_failed", "estop", "card_fault_event"}
)
SYNC_ID = 0x021
# SCHED_FIFO priority of the closed-loop test (1..99: above every ordinary process, far
# below hil run --rt's 80 and the kernel's threads), and the CPU time an RT thread may
# take without blocking before the kernel sends it SIGXCPU (RLIMIT_RTTIME, us): more
# than a process's start (imports, the controller's design), and a runaway thread is
# killed after it instead of holding a CPU for the rest of the test.
RT_PRIORITY = 10
RT_CPU_MAX_US = 10_000_000


@contextmanager
def _realtime() -> Iterator[bool]:
    """This thread, and the threads and processes it starts meanwhile, under SCHED_FIFO
    at :data:`RT_PRIORITY` with :data:`RT_CPU_MAX_US`; yields whether the system allowed
    it (if not, nothing changed). Restored on the way out."""
    policy, param = os.sched_getscheduler(0), os.sched_getparam(0)
    limit = resource.getrlimit(resource.RLIMIT_RTTIME)
    try:
        # the soft limit only: SIGXCPU (the hard one, SIGKILL, could not be raised back)
        resource.setrlimit(resource.RLIMIT_RTTIME, (RT_CPU_MAX_US, limit[1]))
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(RT_PRIORITY))
    except OSError:
        resource.setrlimit(resource.RLIMIT_RTTIME, limit)
        yield False
        return
    try:
        yield True
    finally:
        os.sched_setscheduler(0, policy, param)
        resource.setrlimit(resource.RLIMIT_RTTIME, limit)


def _qemu_pids() -> set[int]:
    out = subprocess.run(["pgrep", "-x", "qemu-system-arm"], capture_output=True, text=True)
    return {int(p) for p in out.stdout.split()}


def _loop_feedback_ms(cycles: int = 200) -> list[float]:
    """Sync -> FeedbackTime through the emulated MCU here, ms, in cycle order, for
    ``cycles`` cycles of a host's 200 Hz loop (Sync, feedback, Command, a HostHeartbeat
    every 20; the drive enabled, the plant held): what the host's 4 ms window has to
    hold. A feedback that never came counts as 100 ms. The host here shares this
    process's GIL with the card's report reader (the chain itself is a process of its
    own) and pytest's heap: its switch interval is 0.2 ms meanwhile and the heap frozen
    (``gc.freeze``), so that neither holds this host's loop, as ``hil run`` is not."""
    from sim_backend.pil_card import PilCard

    switch = sys.getswitchinterval()
    sys.setswitchinterval(min(switch, 0.0002))
    # and the objects made so far frozen out of the collector: a full collection of
    # this (pytest's) heap holds this host's loop for tens of ms
    gc.collect()
    gc.freeze()
    try:
        return _feedback_loop(PilCard(make_params(), node_id=1, hold=True), cycles)
    finally:
        gc.unfreeze()
        sys.setswitchinterval(switch)


def _feedback_loop(card: Any, cycles: int) -> list[float]:
    with card:
        card.start()
        assert card.wait_started(20.0)
        fd = os.open(card.pty_path, os.O_RDWR | os.O_NOCTTY)
        deframer = Deframer("rtt")

        def send(msg: object) -> None:
            os.write(fd, encode_frame(*encode(msg, 1)))  # type: ignore[arg-type]

        def answered(arb_id: int, timeout_s: float) -> bool:
            end = time.perf_counter() + timeout_s
            while (left := end - time.perf_counter()) > 0.0:
                r, _, _ = select.select([fd], [], [], left)
                if r and any(a == arb_id for a, _ in deframer.feed(os.read(fd, 4096))):
                    return True
            return False

        try:
            send(m.AxisEnable(0x01, True))
            assert answered(0x251, 10.0), "the card did not enable its drive"
            rtt: list[float] = []
            t0 = time.perf_counter()
            for k in range(cycles):
                time.sleep(max(0.0, t0 + 0.005 * k - time.perf_counter()))
                sent = time.perf_counter()
                send(m.Sync(k))
                ok = answered(0x141, 0.1)
                rtt.append((time.perf_counter() - sent) * 1e3 if ok else 100.0)
                send(m.Command(k, 0, m.CommandMode.ACCELERATION, 0))
                if k % 20 == 0:
                    send(m.HostHeartbeat(k & 0xFF))
            send(m.AxisEnable(0x01, False))
            return rtt
        finally:
            os.close(fd)


def test_without_qemu_one_line_and_exit_3(tmp_path: Path) -> None:
    env = dict(os.environ, PATH=str(tmp_path))  # neither qemu nor the cross compiler
    run = subprocess.run(
        [*SIM, "--firmware", "qemu", "--duration", "1", "--log", str(tmp_path / "s.mcap")],
        capture_output=True,
        text=True,
        cwd=REPO,
        env=env,
        timeout=120,
    )
    assert run.returncode == ExitCode.BACKEND_UNAVAILABLE, run.stderr
    lines = run.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("hil: error: --firmware qemu needs ")
    assert not (tmp_path / "s.mcap").exists()


@pytest.mark.parametrize(
    "args",
    [("--transport", "slcan-pty"), ("--lockstep",), ("--fault", "mute:t=1")],
)
def test_what_the_emulated_card_cannot_do_is_exit_2(tmp_path: Path, args: tuple[str, ...]) -> None:
    run = subprocess.run(
        [*SIM, "--firmware", "qemu", *args, "--duration", "1", "--log", str(tmp_path / "s.mcap")],
        capture_output=True,
        text=True,
        cwd=REPO,
        timeout=120,
    )
    assert run.returncode == ExitCode.USAGE, run.stderr
    assert len(run.stderr.strip().splitlines()) == 1 and "--firmware qemu" in run.stderr
    assert not (tmp_path / "s.mcap").exists()


@needs_qemu
def test_host_sigkill_trips_the_image_watchdog(tmp_path: Path) -> None:
    sim_log, host_log = tmp_path / "sim.mcap", tmp_path / "host.mcap"
    sets = [arg for a in RELAXED for arg in ("--set", a)]
    before = _qemu_pids()
    # upright: driven on late feedback, the cart must not reach a switch before the kill
    sim, path = start_sim(
        *("--firmware", "qemu", "--log", str(sim_log), "--initial-angle", "0"),
        stderr_path=tmp_path / "sim.err",
    )
    qemu = _qemu_pids() - before
    host: subprocess.Popen[str] | None = None
    try:
        assert len(qemu) == 1, qemu
        with open(tmp_path / "host.err", "w") as host_err:
            host = subprocess.Popen(
                [
                    *HIL,
                    *("run", "--backend", f"serial:{path}", "--duration", "60"),
                    *("--log", str(host_log), "--no-live", "--yes", "--start", "now", *sets),
                ],
                stdout=subprocess.DEVNULL,
                stderr=host_err,
                text=True,
                cwd=REPO,
            )
        # the card enabled its drive for the host (the plant's event): kill the host then
        deadline = time.monotonic() + 60.0
        while True:
            assert host.poll() is None, (tmp_path / "host.err").read_text()
            assert time.monotonic() < deadline, "the host never enabled the drive"
            run = _read_live(sim_log)
            if run is not None and any(e["kind"] == "enable" for e in run.topic("/sim/events")):
                break
            time.sleep(0.05)
        os.kill(host.pid, signal.SIGKILL)
        assert host.wait(30) == -signal.SIGKILL, (tmp_path / "host.err").read_text()
        deadline = time.monotonic() + 60.0
        while True:
            assert sim.poll() is None, (tmp_path / "sim.err").read_text()
            assert time.monotonic() < deadline, (tmp_path / "sim.err").read_text()
            run = _read_live(sim_log)
            if run is not None and any(e["kind"] == "watchdog" for e in run.topic("/sim/events")):
                break
            time.sleep(0.1)
        rc, out = stop_sim(sim, signal.SIGTERM)
    finally:
        _kill(host)
        _kill(sim)
    assert rc == ExitCode.INTERRUPTED, (tmp_path / "sim.err").read_text()
    assert "stopped (SIGTERM)" in out and " 0 Syncs" not in out
    assert not (qemu & _qemu_pids()), "QEMU outlived hil sim"
    sim_run = read_run(sim_log)
    assert not sim_run.truncated
    assert sim_run.metadata[SIM_METADATA]["firmware"] == '"qemu"'
    events = sim_run.topic("/sim/events")
    kinds = [e["kind"] for e in events]
    # enabled by the host, then disabled by the card's watchdog: the dead host disabled nothing
    assert kinds == ["enable", "watchdog"], events
    assert "drive disabled" in events[1]["message"]
    truth = sim_run.topic("/sim/truth")
    assert truth and truth[-1]["t"] <= events[1]["t"]
    assert any(t["drive_enabled"] for t in truth)


def _chain_pids(parent: int) -> set[int]:
    """The chain processes (``python -m sim_backend.pil_chain``) whose parent is ``parent``."""
    found = set()
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            with open(f"/proc/{entry}/cmdline", "rb") as f:
                argv = f.read().split(b"\0")
            with open(f"/proc/{entry}/stat") as f:
                ppid = int(f.read().rsplit(")", 1)[1].split()[1])
        except (OSError, ValueError, IndexError):
            continue  # gone meanwhile
        if ppid == parent and b"sim_backend.pil_chain" in argv:
            found.add(int(entry))
    return found


def _alive(pids: set[int]) -> set[int]:
    return {p for p in pids if os.path.exists(f"/proc/{p}")}


@needs_qemu
def test_sim_killed_leaves_no_qemu(tmp_path: Path) -> None:
    before = _qemu_pids()
    sim, _ = start_sim("--firmware", "qemu", "--log", str(tmp_path / "s.mcap"))
    try:
        qemu = _qemu_pids() - before
        assert len(qemu) == 1
        chain = _chain_pids(sim.pid)
        assert len(chain) == 1, chain  # the plant and USART1's bridge, a process of its own
        sim.kill()  # SIGKILL: no cleanup runs in hil sim; PR_SET_PDEATHSIG ends both
        sim.wait(30)
        deadline = time.monotonic() + 10.0
        while (qemu & _qemu_pids() or _alive(chain)) and time.monotonic() < deadline:
            time.sleep(0.05)
        assert not (qemu & _qemu_pids()), "QEMU outlived hil sim"
        assert not _alive(chain), "the chain process outlived hil sim"
    finally:
        _kill(sim)


@needs_qemu
def test_balances_30_s_through_the_emulated_mcu(tmp_path: Path) -> None:
    """The issue's two commands balance 30 s with no trip (strict).

    This VM's hypervisor stops a virtual CPU for 8-50 ms now and then, outside any
    software (docs/porting.md, "What tripped the 30 s loop, traced"); a stall that covers
    two of the host's 4 ms feedback windows trips it. So an attempt may be retried, at
    most :data:`ATTEMPTS` in all, only when its trip is proven to be a stall and nothing
    else (:func:`_proven_stall`): the host exited 4 on ``feedback_timeout``, its log shows
    the reason and the drive disabled, the sim's log shows the drive disabled (and no
    fault of the card), the rig did not fall, and the missed feedback frames did arrive
    later, decoded whole (the host keeps only frames whose CRC holds): late, not lost.
    Any other outcome fails at once. Each attempt's outcome is printed (``-rA``).

    Measured here with the chain in a process of its own (docs/porting.md): 6 of 44
    attempts tripped, about one in seven, every one a proven stall, in bursts (up to
    three runs in a row within two minutes, the code before the change alike): three
    attempts are not independent, and a burst can still fail this test."""
    with _realtime() as rt:
        _balance_30_s(tmp_path, "SCHED_FIFO" if rt else "no real-time scheduling")


def _precheck() -> tuple[bool, str]:
    """One 200-cycle measurement (:func:`_loop_feedback_ms`): whether it is fit for the
    loop, and its figures."""
    rtt = _loop_feedback_ms()
    p90_ms = sorted(rtt)[int(0.9 * len(rtt))]
    late = sum(1 for v in rtt if v > 4.0)
    in_a_row = sum(1 for a, b in itertools.pairwise(rtt) if a > 4.0 and b > 4.0)
    figures = (
        f"a Sync's feedback took {p90_ms:.1f} ms (90th percentile), {late} missed the "
        f"host's 4 ms window, {in_a_row} times two in a row (load average "
        f"{os.getloadavg()[0]:.1f})"
    )
    return p90_ms <= FEEDBACK_P90_MAX_MS and not in_a_row, figures


def _balance_30_s(tmp_path: Path, scheduling: str) -> None:
    # A second measurement only if the first one failed: one second of a busy machine
    # (a burst of another process's start) is not a machine too loaded for the loop.
    tries: list[str] = []
    for _ in range(PRECHECK_TRIES):
        fit, figures = _precheck()
        tries.append(figures)
        if fit:
            break
    else:
        pytest.skip(
            f"this machine is too loaded for a 200 Hz loop ({scheduling}): through the "
            f"emulated MCU, in 200 cycles at 200 Hz, measured {len(tries)} times: "
            + "; ".join(tries)
            + f"; the loop needs <= {FEEDBACK_P90_MAX_MS:.1f} ms and never two in a row"
        )
    precheck = tries[-1]
    print(f"precheck ({scheduling}): {precheck}")
    stalls: list[str] = []
    for attempt in range(1, ATTEMPTS + 1):
        stall = _attempt(tmp_path / f"attempt{attempt}", f"({scheduling}; precheck: {precheck})")
        if stall is None:
            print(f"attempt {attempt}: balanced 30 s, no trip")
            return
        print(f"attempt {attempt}: tripped on a proven stall: {stall}")
        stalls.append(stall)
    pytest.fail(f"{ATTEMPTS} attempts, each tripped on a stall: " + "; ".join(stalls))


def _attempt(out: Path, context: str) -> str | None:
    """One run of the issue's two commands: None if it balanced 30 s with no trip, the
    proof if it tripped on a stall (:func:`_proven_stall`); any other outcome fails."""
    out.mkdir()
    sim_log, host_log = out / "sim.mcap", out / "host.mcap"
    sim, path = start_sim("--firmware", "qemu", "--log", str(sim_log))
    try:
        # the command: the default rig and safety settings
        host = subprocess.run(
            [
                *HIL,
                *("run", "--backend", f"serial:{path}", "--yes", "--start", "now"),
                *("--duration", "30", "--log", str(host_log), "--no-live"),
            ],
            capture_output=True,
            text=True,
            cwd=REPO,
            timeout=180,
        )
        rc, _ = stop_sim(sim, signal.SIGTERM)
    finally:
        _kill(sim)
    report = f"{context} host exit {host.returncode}: " + host.stderr[-2000:] + host.stdout[-1500:]
    assert rc == ExitCode.INTERRUPTED, f"hil sim exit {rc}; {report}"
    sim_run, host_run = read_run(sim_log), read_run(host_log)
    if host.returncode != 0:
        proof = _proven_stall(host, host_run, sim_run)
        assert proof is not None, report
        return proof
    kinds = [e["kind"] for e in sim_run.topic("/sim/events")]
    # enabled once by the host, disabled once by it at the end: no fault on the card
    assert kinds == ["enable", "disable"], kinds
    truth = sim_run.topic("/sim/truth")
    assert len(truth) >= 5950  # 30 s at 200 Hz, a few missed feedbacks aside
    assert max(abs(t["x_m"]) for t in truth) < 0.30  # inside the soft limit throughout
    assert max(abs(t["theta_rad"][0]) for t in truth[-200:]) < 0.05
    # the host's own log: its 30 s, the drive enabled once and disabled at the end
    events = [e["kind"] for e in host_run.topic("/events")]
    assert events.count("enabled") == 1 and events[-1] == "disabled", events
    return None


def _proven_stall(
    host: subprocess.CompletedProcess[str], host_run: Any, sim_run: Any
) -> str | None:
    """What proves that the host's trip was the chain stalling and nothing else, or None.

    All of: exit 4 (``CARD_TIMEOUT``) on ``feedback_timeout``; the host's events only
    the handshake, the enable, missed feedback, the timeout and the drive disabled (by
    its disable, or by the EStop it sends when the disable's Ack is late, which the card
    reports as ESTOP faults); the sim's: the enable, then the host's disable or EStop
    only, no other fault of the card; the truth up to the trip upright and inside
    the soft limit; the two missed Syncs' feedback sets (four AxisFeedback and the
    FeedbackTime each) in the host's ``/can/rx``, decoded whole, after the window."""
    if host.returncode != ExitCode.CARD_TIMEOUT or "feedback_timeout" not in host.stderr:
        return None
    events = host_run.topic("/events")
    kinds = [e["kind"] for e in events]
    if not kinds or not set(kinds) <= STALL_HOST_EVENTS or kinds[-1] not in ("disabled", "estop"):
        return None
    for i, e in enumerate(events):  # the card's ESTOP is the host's EStop, only after
        if e["kind"] == "card_fault_event":  # its disable's Ack came late
            if "disable_failed" not in kinds[:i] or not e["message"].endswith(": ESTOP"):
                return None
    timeout = [e["message"] for e in events if e["kind"] == "feedback_timeout"]
    found = re.search(r"k=(\d+) \(seq (\d+)\)", timeout[0]) if len(timeout) == 1 else None
    if found is None:
        return None
    k, seq = int(found[1]), int(found[2])
    sim_kinds = [e["kind"] for e in sim_run.topic("/sim/events")]
    if sim_kinds[:1] != ["enable"] or not sim_kinds[1:]:
        return None
    if not set(sim_kinds[1:]) <= {"disable", "estop"}:
        return None  # a fault of the card, or a second enable
    if any(
        e["kind"] == "estop" and "EStop received" not in e["message"]
        for e in sim_run.topic("/sim/events")
    ):
        return None
    truth = sim_run.topic("/sim/truth")
    if not truth or max(abs(t["x_m"]) for t in truth) >= 0.30:
        return None
    if max(abs(th) for t in truth for th in t["theta_rad"]) >= 0.2:
        return None  # the rig fell
    sent: dict[int, float] = {}
    for frame in logged_frames(host_run, "/can/tx"):
        if frame.arbitration_id == SYNC_ID:
            sent.setdefault(int.from_bytes(frame.data[:2], "little"), frame.timestamp)
    got: dict[int, list[tuple[float, Any]]] = {}
    for frame in logged_frames(host_run, "/can/rx"):
        try:
            _, msg = decode(frame.arbitration_id, bytes(frame.data))
        except ProtocolError:
            return None  # not a frame this card sends: corrupted
        if isinstance(msg, m.AxisFeedback | m.FeedbackTime):
            got.setdefault(msg.seq, []).append((frame.timestamp, msg))
    late = []
    for s in ((seq - 1) & 0xFFFF, seq):
        answers = got.get(s, [])
        axes = {x.axis for _, x in answers if isinstance(x, m.AxisFeedback)}
        times = [t for t, x in answers if isinstance(x, m.FeedbackTime)]
        if s not in sent or axes != {0, 1, 2, 3} or len(times) != 1:
            return None  # lost, or a duplicate: not a stall
        late_ms = (times[0] - sent[s]) * 1e3
        if late_ms <= FEEDBACK_WINDOW_MS:
            return None  # it was in time: the host tripped for another reason
        late.append(f"seq {s} {late_ms:.1f} ms")
    return (
        f"k = {k}: both missed feedback sets arrived whole and late ({', '.join(late)} after "
        f"their Sync), the drive disabled on the host ({kinds[-1]}) and on the card "
        f"({sim_kinds[-1]}), load average {os.getloadavg()[0]:.1f}"
    )


@needs_qemu
@pytest.mark.parametrize("fault", ["stall", "lost"])
def test_only_a_stall_of_the_chain_is_a_proven_stall(tmp_path: Path, fault: str) -> None:
    """The retry's rule on real trips: the chain process stopped 30 ms (SIGSTOP, as the
    hypervisor stops a CPU) is a proven stall, with the drive disabled on both sides; the
    chain killed (its answers lost) is not. Under SCHED_FIFO where allowed, as the 30 s
    run (without it, a loaded machine trips the host's own loop-health first)."""
    with _realtime():
        _trip(tmp_path, fault)


def _trip(tmp_path: Path, fault: str) -> None:
    sim_log, host_log = tmp_path / "sim.mcap", tmp_path / "host.mcap"
    sim, path = start_sim("--firmware", "qemu", "--log", str(sim_log))
    host: subprocess.Popen[str] | None = None
    try:
        (chain,) = _chain_pids(sim.pid)
        host = subprocess.Popen(
            [
                *HIL,
                *("run", "--backend", f"serial:{path}", "--yes", "--start", "now"),
                *("--duration", "30", "--log", str(host_log), "--no-live"),
            ],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            cwd=REPO,
        )
        deadline = time.monotonic() + 60.0
        while True:  # the host's loop runs: the card enabled its drive
            assert host.poll() is None and time.monotonic() < deadline, host.stderr
            run = _read_live(sim_log)
            if run is not None and any(e["kind"] == "enable" for e in run.topic("/sim/events")):
                break
            time.sleep(0.05)
        time.sleep(0.5)
        if fault == "stall":
            os.kill(chain, signal.SIGSTOP)
            time.sleep(0.03)
            os.kill(chain, signal.SIGCONT)
        else:
            os.kill(chain, signal.SIGKILL)
        out, err = host.communicate(timeout=120)
        sim.send_signal(signal.SIGTERM)
        sim.communicate(timeout=30)
    finally:
        _kill(host)
        _kill(sim)
    done = subprocess.CompletedProcess(host.args, host.returncode, out, err)
    proof = _proven_stall(done, read_run(host_log), read_run(sim_log))
    if fault == "stall":
        assert proof is not None, err[-2000:]
        assert "arrived whole and late" in proof
    else:
        assert host.returncode != 0 and proof is None, (host.returncode, err[-2000:])
