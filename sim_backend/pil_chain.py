"""The PIL card's chain, in a process of its own: ``python -m sim_backend.pil_chain``.

:class:`sim_backend.pil_card.PilCard` starts QEMU, then this process with QEMU's end
of the card's USART1 (its mux chardev's socket), the two plant FIFOs of the image's
semihosting link, the pty's master (and slave, for its backlog), a control pipe from
the parent and a report pipe to it. One thread runs one ``select`` loop over them:

* the plant FIFO: each request of the image to :class:`sim_backend.pil_plant.PilPlant`,
  answered with one ``write`` (QEMU's CPU thread waits for it in its trap);
* QEMU's socket -> the pty master (the card's frames to the host, dropped while the
  host has not read 4096 bytes, as a cable drops them);
* the pty master -> QEMU's socket, every 0x00 doubled (the mux's escape character);
* the control pipe: :data:`CTL_INJECT` (a port fault for the plant to ask for),
  :data:`CTL_SYNC` (a barrier: the report so far, then the plant's truth now);
  end-of-file is the parent gone or closing: the process exits.

What the parent's log needs goes to the report pipe in batches (at most every
:data:`FLUSH_S`, off the path between the host's bytes and the card's): the frames on
USART1 with plant time (if asked), the truth of each latch by seq, the card's events, the
plant's status, log records. The pipe is non-blocking: a parent that does not read never
stops the chain; beyond :data:`OUT_MAX` bytes unread a batch is dropped (its events
kept) and counted (``log_dropped``, in every status).

Why a process: in the parent's process the chain shared one GIL with the log writer;
a stall of whichever thread held it (a full garbage collection, or this VM's hypervisor
stopping the virtual CPU under it) stopped the plant and the bridge together
(docs/porting.md). The heap made before the loop is frozen out of the collector and
the collector is disabled: the loop makes no reference cycles (what it allocates are
bytes, tuples, the plant's truths and dicts, freed by reference counting); a
generation-1 collection runs at most once a second right after the card's answer to a
Sync has gone to the host (the quietest moment of a cycle), and what it found
(``gc_collected``, expected 0) and its longest run are in the status.

The process dies with its parent (``PR_SET_PDEATHSIG``, and end-of-file on the control
pipe). An error here is reported (:data:`R_ERROR`) and ends the process; the image then
finds its plant link closed and latches ``HIL_FAULT_DRIVE`` (drive disabled), and the
parent stops the run with the reason.
"""

from __future__ import annotations

import ctypes
import fcntl
import gc
import logging
import marshal
import os
import pickle
import select
import signal
import socket
import struct
import sys
import termios
import time
from collections.abc import Callable
from typing import Any, Final

from firmware_protocol import encode
from firmware_protocol.messages import MessageId, Sync
from firmware_protocol.serial_framing import Deframer, encode_frame
from sim_backend.card_types import CardEvent
from sim_backend.pil_plant import Inject, PilPlant
from sim_backend.truth import Truth

__all__ = [
    "CTL_INJECT",
    "CTL_SYNC",
    "FLUSH_S",
    "OUT_MAX",
    "ChainConfig",
    "die_with_parent",
    "read_message",
    "truth_from",
    "write_message",
]

_log = logging.getLogger(__name__)

# report records (child -> parent): a tuple whose first item is the kind
R_FRAME: Final = 0  # (R_FRAME, direction, t_s, arb_id, data)
R_TRUTH: Final = 1  # (R_TRUTH, seq, truth fields, counts)
R_EVENT: Final = 2  # (R_EVENT, t_s, kind, message)
R_STATUS: Final = 3  # (R_STATUS, dict)
R_COST: Final = 4  # (R_COST, dict)
R_LOG: Final = 5  # (R_LOG, levelno, logger name, message, pathname, lineno)
R_READY: Final = 6  # (R_READY,): warmed up, the host may connect
R_SYNC: Final = 7  # (R_SYNC, token, truth fields now)
R_ERROR: Final = 8  # (R_ERROR, message): the chain stops
R_TRACE: Final = 9  # (R_TRACE, dict): the trace, once, on the way out (if asked)
# control messages (parent -> child)
CTL_INJECT: Final = 0  # (CTL_INJECT, Inject value)
CTL_SYNC: Final = 1  # (CTL_SYNC, token)
# kept when a batch is dropped: rare, and each says something the parent must know
_NEVER_DROPPED: Final = frozenset({R_EVENT, R_COST, R_READY, R_SYNC, R_ERROR, R_TRACE})

FLUSH_S: Final = 0.005
OUT_MAX: Final = 1 << 20
_BACKLOG_MAX: Final = 4096  # bytes the host has not read: drop whole chunks beyond it
_WARM_UP_S: Final = 10.0
_GC_EVERY_S: Final = 1.0
_LEN: Final = struct.Struct("<I")
_INT: Final = struct.Struct("i")
_NO_INT: Final = bytes(_INT.size)
_TRUTH_FIELDS: Final = Truth.__slots__

ChainConfig = dict[str, Any]
"""What the parent sends first (pickled): ``params``, ``seed``, ``initial_angle_rad``,
``hold``, ``node_id``, ``tap`` (bool: report the frames), ``trace`` (bool)."""


def write_message(fd: int, payload: bytes) -> None:
    """One length-prefixed message, written whole (blocking ``fd``)."""
    data = _LEN.pack(len(payload)) + payload
    while data:
        data = data[os.write(fd, data) :]


def read_message(fd: int) -> bytes | None:
    """One length-prefixed message from a blocking ``fd``, or None at end-of-file."""
    head = _read_exactly(fd, _LEN.size)
    if head is None:
        return None
    return _read_exactly(fd, _LEN.unpack(head)[0])


def _read_exactly(fd: int, n: int) -> bytes | None:
    buf = bytearray()
    while len(buf) < n:
        chunk = os.read(fd, n - len(buf))
        if not chunk:
            return None
        buf += chunk
    return bytes(buf)


def truth_from(fields: tuple[Any, ...]) -> Truth:
    """A :class:`Truth` from the fields a record carries."""
    return Truth(*fields)


def _fields(truth: Truth) -> tuple[Any, ...]:
    return tuple(getattr(truth, name) for name in _TRUTH_FIELDS)


class _Forward(logging.Handler):
    def __init__(self, put: Callable[[tuple[Any, ...]], None]) -> None:
        super().__init__(logging.INFO)
        self._put = put

    def emit(self, record: logging.LogRecord) -> None:
        self._put(
            (
                R_LOG,
                record.levelno,
                record.name,
                record.getMessage(),
                record.pathname,
                record.lineno,
            )
        )


class _Chain:
    """The loop and its state (one thread: no locks)."""

    def __init__(self, cfg: ChainConfig, fds: list[int]) -> None:
        self.ctl, self.out, sock_fd, self.rx, self.tx, self.master, self.slave = fds
        self.sock = socket.socket(fileno=sock_fd)
        self.sock.setblocking(True)
        os.set_blocking(self.out, False)
        self.node_id = int(cfg["node_id"])
        self.plant = PilPlant(
            cfg["params"],
            seed=cfg["seed"],
            initial_angle_rad=cfg["initial_angle_rad"],
            hold=cfg["hold"],
        )
        self.tap = bool(cfg["tap"])
        self.trace: dict[str, Any] | None = (
            {"sync_s": {}, "answer_s": {}, "slow_plant": [], "gc": []} if cfg["trace"] else None
        )
        self.pending: list[tuple[Any, ...]] = []
        self.out_buf = bytearray()
        self.dirty = True
        self.last_flush = 0.0
        self.log_dropped = 0
        self.tx_dropped = 0
        self.gc_runs = self.gc_collected = 0
        self.gc_max_ms = 0.0
        self.last_gc = time.monotonic()
        self.last_cost: object = None
        self.to_card, self.from_card = Deframer("pil-host"), Deframer("pil-card")
        self.feedback_time_id = int(MessageId.FEEDBACK_TIME) << 4 | self.node_id
        self.sync_id = int(MessageId.SYNC) << 4 | self.node_id
        self.plant.on_latch = self._on_latch
        self.plant.on_event = self._on_event
        self.put = self.pending.append

    def _on_latch(self, seq: int, truth: Truth, counts: tuple[int, int, int, int]) -> None:
        self.put((R_TRUTH, seq, _fields(truth), counts))

    def _on_event(self, event: CardEvent) -> None:
        self.put((R_EVENT, event.t_s, event.kind, event.message))

    # --- the report --------------------------------------------------------------

    def status(self) -> dict[str, Any]:
        p = self.plant
        return {
            "ticks_seen": p.ticks_seen,
            "exchanges": p.exchanges,
            "time_s": p.time_s,
            "drive_enabled": p.drive_enabled,
            "fatal_reason": p.fatal_reason,
            "boots": p.boots,
            "tx_dropped": self.tx_dropped,
            "log_dropped": self.log_dropped,
            "gc_runs": self.gc_runs,
            "gc_collected": self.gc_collected,
            "gc_max_ms": self.gc_max_ms,
        }

    def flush(self, now: float) -> None:
        """The records so far into the report pipe, as far as it takes them now."""
        self.last_flush = now
        if self.plant.cost is not self.last_cost:
            self.last_cost = self.plant.cost
            self.put((R_COST, self.plant.cost))
        if self.dirty:
            self.dirty = False
            self.put((R_STATUS, self.status()))
        if self.pending:
            if len(self.out_buf) > OUT_MAX:  # the parent does not read: drop, count
                kept = [r for r in self.pending if r[0] in _NEVER_DROPPED]
                self.log_dropped += len(self.pending) - len(kept)
                self.pending[:] = kept
                self.dirty = True  # the count goes with the next status
            if self.pending:
                blob = marshal.dumps(self.pending)
                self.out_buf += _LEN.pack(len(blob)) + blob
                self.pending.clear()
        if self.out_buf:
            try:
                del self.out_buf[: os.write(self.out, self.out_buf)]
            except BlockingIOError:
                pass

    def finish(self, record: tuple[Any, ...] | None) -> None:
        """The last report (blocking, bounded): what is left, ``record``, the trace."""
        if record is not None:
            self.put(record)
        if self.trace is not None:
            trace = self.trace
            trace["gc_max_ms"] = self.gc_max_ms
            self.put((R_TRACE, trace))
        self.dirty = True
        deadline = time.monotonic() + 2.0
        try:
            self.flush(time.monotonic())
            while self.out_buf and time.monotonic() < deadline:
                select.select([], [self.out], [], 0.1)
                self.flush(time.monotonic())
        except OSError:  # the parent has gone: nobody to tell
            return

    # --- the loop ----------------------------------------------------------------

    def plant_request(self) -> None:
        try:
            chunk = os.read(self.rx, 4096)
        except BlockingIOError:
            return
        if self.trace is None:
            answer = self.plant.feed(chunk)
        else:
            t0 = time.monotonic()
            answer = self.plant.feed(chunk)
            if time.monotonic() - t0 > 0.001:
                self.trace["slow_plant"].append((t0, time.monotonic() - t0))
        if answer:
            os.write(self.tx, answer)  # one write: the image reads it whole
        self.dirty = True

    def backlog(self) -> int:
        """Bytes of the card's the host has not read yet (FIONREAD on the pty's slave)."""
        return int(_INT.unpack(fcntl.ioctl(self.slave, termios.FIONREAD, _NO_INT))[0])

    def tapped(self, direction: str, deframer: Deframer, chunk: bytes) -> list[tuple[int, bytes]]:
        """The frames in ``chunk``, reported if the parent asked for them."""
        frames = deframer.feed(chunk)
        if self.tap:
            t_s = self.plant.time_s
            for arb_id, data in frames:
                self.put((R_FRAME, direction, t_s, arb_id, data))
        return frames

    def collect(self, now: float) -> None:
        """A generation-1 collection, at most once a second (see the module's doc)."""
        if now - self.last_gc < _GC_EVERY_S:
            return
        t0 = time.perf_counter()
        self.gc_collected += gc.collect(1)
        ms = (time.perf_counter() - t0) * 1e3
        self.gc_runs += 1
        self.gc_max_ms = max(self.gc_max_ms, ms)
        if self.trace is not None:
            self.trace["gc"].append((now, ms))
        self.last_gc = time.monotonic()
        self.dirty = True

    def warm_up(self) -> None:
        """One Sync through USART1 before the host can connect, its answers dropped
        (QEMU translates guest code on its first run: the first Sync took 13.4 ms, the
        later ones 4.3, medians of 8 fresh cards at a load average of 12;
        docs/porting.md). The card answers any Sync and the plant latches for it (seq
        0xFFFF, not reported: the tap is not running yet)."""
        deadline = time.monotonic() + _WARM_UP_S
        sent = False
        deframer = Deframer("pil-warm-up")
        while time.monotonic() < deadline:
            if not sent and self.plant.ticks_seen > 0:
                sync = encode_frame(*encode(Sync(0xFFFF), self.node_id))
                self.sock.sendall(sync.replace(b"\0", b"\0\0"))
                sent, deadline = True, time.monotonic() + _WARM_UP_S
            r, _, _ = select.select([self.rx, self.sock.fileno(), self.ctl], [], [], 0.1)
            if self.rx in r:
                self.plant_request()
            if self.sock.fileno() in r:
                chunk = self.sock.recv(4096)
                if not chunk:
                    raise ConnectionError("QEMU closed the card's USART1")
                if sent and any(a == self.feedback_time_id for a, _ in deframer.feed(chunk)):
                    break
            if self.ctl in r and not self.control():
                raise EOFError
        self.pending[:] = [r for r in self.pending if r[0] != R_TRUTH]  # seq 0xFFFF
        self.put((R_READY,))
        self.flush(time.monotonic())

    def control(self) -> bool:
        """One control message; False at end-of-file (the parent closes or died)."""
        raw = read_message(self.ctl)
        if raw is None:
            return False
        kind, value = marshal.loads(raw)
        if kind == CTL_INJECT:
            self.plant.inject(Inject(value))
        elif kind == CTL_SYNC:
            self.dirty = True
            self.put((R_SYNC, value, _fields(self.plant.truth())))
            self.flush(time.monotonic())
        return True

    def run(self) -> tuple[Any, ...] | None:
        """The loop, until the parent closes (None) or the chain fails (an error)."""
        try:
            self.warm_up()
        except EOFError:
            return None
        sock, master, rx, ctl = self.sock, self.master, self.rx, self.ctl
        sock_fd = sock.fileno()
        rlist = [rx, sock_fd, master, ctl]
        trace = self.trace
        while True:
            wait = None
            if self.pending or self.out_buf or self.dirty:
                wait = max(0.0, self.last_flush + FLUSH_S - time.monotonic())
            r, _, _ = select.select(rlist, [], [], wait)
            if rx in r:  # QEMU's CPU thread waits in its trap: first
                self.plant_request()
            if sock_fd in r:
                chunk = sock.recv(4096)
                if not chunk:
                    return (R_ERROR, "QEMU closed the card's USART1")
                if self.backlog() > _BACKLOG_MAX:
                    self.tx_dropped += len(chunk)  # nobody reads: drop, as a cable
                    self.dirty = True
                else:
                    os.write(master, chunk)
                answered = False
                for arb_id, data in self.tapped("tx", self.from_card, chunk):
                    if arb_id == self.feedback_time_id:
                        answered = True
                        if trace is not None and len(data) >= 2:
                            trace["answer_s"].setdefault(data[0] | data[1] << 8, time.monotonic())
                if answered:
                    self.collect(time.monotonic())
            if master in r:
                try:
                    chunk = os.read(master, 4096)
                except BlockingIOError:
                    chunk = b""
                if chunk:
                    sock.sendall(chunk.replace(b"\0", b"\0\0"))  # the mux's escape
                    frames = self.tapped("rx", self.to_card, chunk)
                    if trace is not None:
                        for arb_id, data in frames:
                            if arb_id == self.sync_id and len(data) >= 2:
                                seq = data[0] | data[1] << 8
                                trace["sync_s"].setdefault(seq, time.monotonic())
            if ctl in r and not self.control():
                return None
            now = time.monotonic()
            if now - self.last_flush >= FLUSH_S:
                self.flush(now)
                if now - self.last_gc > 2 * _GC_EVERY_S:  # no host: collect anyway
                    self.collect(now)


def die_with_parent(parent_pid: int) -> None:  # pragma: no cover - runs in a child
    """Have the kernel SIGKILL this process when its parent dies (``PR_SET_PDEATHSIG``),
    and exit at once if ``parent_pid`` already died before the call (then the signal
    would never come). Used by the chain itself and, as ``preexec_fn``, for QEMU."""
    libc = ctypes.CDLL(None, use_errno=True)
    libc.prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG
    if os.getppid() != parent_pid:  # the parent died before the prctl
        os._exit(1)


def main(argv: list[str]) -> int:
    """``python -m sim_backend.pil_chain PARENT_PID CTL OUT SOCK RX TX MASTER SLAVE``
    (file descriptors inherited from :class:`sim_backend.pil_card.PilCard`)."""
    if len(argv) != 8 or not all(a.isdigit() for a in argv):
        print(
            "usage: python -m sim_backend.pil_chain PARENT_PID CTL OUT SOCK RX TX MASTER "
            "SLAVE (started by sim_backend.pil_card.PilCard)",
            file=sys.stderr,
        )
        return 2
    parent_pid, *fds = (int(a) for a in argv)
    die_with_parent(parent_pid)
    raw = read_message(fds[0])
    if raw is None:
        return 1
    cfg: ChainConfig = pickle.loads(raw)
    chain = _Chain(cfg, fds)
    root = logging.getLogger()
    root.setLevel(logging.INFO)
    root.addHandler(_Forward(chain.put))
    gc.collect()
    gc.freeze()
    gc.disable()
    try:
        last = chain.run()
    except (OSError, ValueError, EOFError) as err:
        last = (R_ERROR, f"{type(err).__name__}: {err}")
    chain.finish(last)
    return 0 if last is None else 1


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
