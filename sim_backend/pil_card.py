"""The STM32F4 image of the C card firmware, run on QEMU's ``netduinoplus2`` (an
STM32F405) with its plant: a processor-in-the-loop (PIL) card.

* :func:`build_image` builds ``firmware_protocol/c/ports/stm32f4``'s PIL image with its
  Makefile and ``arm-none-eabi-gcc``, cached (like the host library of ``--firmware c``)
  under :func:`firmware_protocol.c_build.cache_dir`, named by a hash of the port's and
  the core's sources, so an edit is rebuilt by the next run.
* :class:`PilCard` starts ``qemu-system-arm`` with the image and semihosting, connects
  the image's plant link (two FIFOs in a temporary directory, QEMU's working directory,
  which the image opens by semihosting) to a :class:`sim_backend.pil_plant.PilPlant`
  (the physics, in a thread of this process) and its USART1, the card's serial
  transport, to a pseudo-terminal that ``hil run --backend serial:PATH`` opens (through
  QEMU's mux chardev, which hands the USART the next received byte as soon as the guest
  has read the last one); every frame on USART1 goes past a tap (for the sim's log).
  QEMU is started with ``PR_SET_PDEATHSIG`` (it dies with this process, even a
  SIGKILLed one) and killed by :meth:`PilCard.close` on every other path.

Without QEMU or the cross compiler, :class:`PilUnavailable` says which is missing.
"""

from __future__ import annotations

import ctypes
import hashlib
import logging
import os
import select
import shutil
import signal
import socket
import subprocess
import tempfile
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Final

from firmware_protocol import encode
from firmware_protocol.c_build import cache_dir, source_dir
from firmware_protocol.messages import MessageId, Sync
from firmware_protocol.serial_framing import Deframer, encode_frame
from sim_backend.params import SimParams
from sim_backend.pil_plant import PilPlant
from sim_backend.pty_link import PtyLink, open_pty

__all__ = ["QEMU", "PilCard", "PilUnavailable", "build_image", "port_dir"]

_log = logging.getLogger(__name__)

QEMU: Final = "qemu-system-arm"
_CROSS_GCC: Final = "arm-none-eabi-gcc"
_MACHINE: Final = "netduinoplus2"
_CONNECT_S: Final = 10.0
_FIFOS: Final = ("pil-to-plant", "pil-from-plant")  # the image's names (plant_pil.c)
_BACKLOG_MAX: Final = 4096  # bytes the host has not read: drop whole chunks beyond it

FrameTap = Callable[[str, float, int, bytes], None]


class PilUnavailable(Exception):
    """The PIL card cannot run here: no QEMU, no cross compiler, or a failed build."""


def port_dir() -> Path:
    """``firmware_protocol/c/ports/stm32f4``."""
    return source_dir() / "ports" / "stm32f4"


def _source_hash(node_id: int) -> str:
    h = hashlib.sha256(f"node={node_id}".encode())
    for path in sorted([*source_dir().glob("*.[ch]"), *port_dir().glob("*")]):
        if path.is_file():
            h.update(path.name.encode())
            h.update(path.read_bytes())
    return h.hexdigest()[:16]


def build_image(node_id: int = 1, out_dir: Path | None = None) -> Path:
    """The PIL image (ELF) for card ``node_id``, built on first use, then cached.

    Raises:
        PilUnavailable: no ``arm-none-eabi-gcc`` or ``make``, or the build failed.
    """
    if shutil.which(_CROSS_GCC) is None:
        raise PilUnavailable(
            f"--firmware qemu needs {_CROSS_GCC} (Debian: apt-get install gcc-arm-none-eabi)"
        )
    if shutil.which("make") is None:
        raise PilUnavailable("--firmware qemu needs make to build the STM32F4 image")
    target = (out_dir or cache_dir()) / f"pil-{_source_hash(node_id)}"
    elf = target / "hil-stm32f4-pil.elf"
    if elf.is_file():
        return elf
    target.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix="pil-build-", dir=target.parent))
    cmd = ["make", "-s", "-C", str(port_dir()), f"OUT={tmp}", f"NODE_ID={node_id}", "pil"]
    run = subprocess.run(cmd, capture_output=True, text=True, check=False)
    if run.returncode != 0:
        shutil.rmtree(tmp, ignore_errors=True)
        first = (run.stderr.strip().splitlines() or ["(no output)"])[0]
        raise PilUnavailable(f"building the STM32F4 image failed: {first}")
    try:
        tmp.rename(target)
    except OSError:  # another process built it meanwhile
        shutil.rmtree(tmp, ignore_errors=True)
    _log.info("built the STM32F4 PIL image %s", elf)
    return elf


def _die_with_parent() -> None:  # pragma: no cover - runs in the child
    libc = ctypes.CDLL(None, use_errno=True)
    libc.prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG


class PilCard:
    """The PIL card: QEMU running the image, its plant, and a pty on its USART1.
    Construct, :meth:`start`, :meth:`close` (or use it as a context manager).

    Args:
        params: the rig's simulation parameters (for the plant).
        node_id: the card's node id (the image is built for it).
        seed: encoder noise seed.
        initial_angle_rad: start angle of every link, rad.
        hold: hold the plant until the drive is first enabled.
        tap: ``tap(direction, t_s, arb_id, data)`` for every frame on USART1 ("rx": to
            the card, "tx": from it), called in the bridge thread with plant time.
        icount: QEMU's ``-icount`` argument (e.g. ``"shift=4,sleep=on"``), or None.

    Raises:
        PilUnavailable: no QEMU, no cross compiler, a failed build, or QEMU did not
            start.
    """

    def __init__(
        self,
        params: SimParams,
        *,
        node_id: int = 1,
        seed: int = 0,
        initial_angle_rad: float = 0.0,
        hold: bool = False,
        tap: FrameTap | None = None,
        icount: str | None = None,
    ) -> None:
        qemu = shutil.which(QEMU)
        if qemu is None:
            raise PilUnavailable(
                f"--firmware qemu needs {QEMU} (Debian: apt-get install qemu-system-arm)"
            )
        self.image = build_image(node_id)
        self.plant = PilPlant(params, seed=seed, initial_angle_rad=initial_angle_rad, hold=hold)
        self._node_id = node_id
        self._qemu_path = qemu
        self._tap = tap
        self._icount = icount
        self._proc: subprocess.Popen[bytes] | None = None
        self._dir = tempfile.mkdtemp(prefix="hil-pil-")
        self._pty: PtyLink | None = None
        self._card_sock: socket.socket | None = None
        self._to_plant: int | None = None
        self._from_plant: int | None = None
        self._threads: list[threading.Thread] = []
        self._stop_r, self._stop_w = os.pipe()
        self._closed = False
        self.error: BaseException | None = None
        self.tx_dropped = 0

    @property
    def pty_path(self) -> str:
        """The host's end of USART1 (``/dev/pts/N``)."""
        if self._pty is None:
            raise RuntimeError("PilCard.start() first")
        return self._pty.slave_path

    @property
    def pid(self) -> int | None:
        """QEMU's process id, while it runs."""
        return None if self._proc is None else self._proc.pid

    def start(self) -> None:
        """Start QEMU, connect the plant and the pty.

        Raises:
            PilUnavailable: QEMU exited or did not connect within 10 s.
            OSError: no pty, FIFO or socket.
        """
        # The plant's FIFOs first, both ends held here (O_RDWR never blocks on Linux), so
        # that QEMU's opens of them (the image's SYS_OPEN) return at once.
        for name in _FIFOS:
            os.mkfifo(os.path.join(self._dir, name), 0o600)
        self._to_plant = os.open(os.path.join(self._dir, _FIFOS[0]), os.O_RDWR | os.O_NONBLOCK)
        self._from_plant = os.open(os.path.join(self._dir, _FIFOS[1]), os.O_RDWR)
        listener = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        card_path = os.path.join(self._dir, "card.sock")
        listener.bind(card_path)
        listener.listen(1)
        listener.settimeout(_CONNECT_S)
        cmd = [self._qemu_path, "-M", _MACHINE, "-kernel", str(self.image)]
        cmd += ["-display", "none", "-monitor", "none", "-nodefaults"]
        cmd += ["-semihosting-config", "enable=on,target=native"]
        if self._icount:
            cmd += ["-icount", self._icount]
        # USART1 through a mux chardev: it holds received bytes that the USART model
        # cannot take yet and hands the next one over when the guest reads DR, in the
        # CPU thread, instead of a round trip through the I/O thread for every byte.
        # Its escape character (Ctrl-A by default, "C-a x" quits QEMU) becomes 0x00,
        # which the bridge doubles in every byte to the card: "0x00 0x00" is a 0x00.
        cmd += ["-echr", "0"]
        cmd += ["-chardev", f"socket,id=card,path={card_path},mux=on", "-serial", "chardev:card"]
        _log.info("starting %s", " ".join(cmd))
        try:
            self._proc = subprocess.Popen(
                cmd,
                cwd=self._dir,
                stdin=subprocess.DEVNULL,
                stdout=subprocess.DEVNULL,
                stderr=subprocess.PIPE,
                preexec_fn=_die_with_parent,
            )
            try:
                self._card_sock, _ = listener.accept()
            except TimeoutError as err:
                raise PilUnavailable(f"{QEMU} did not connect: {self._qemu_error()}") from err
        except BaseException:
            listener.close()
            self.close()
            raise
        listener.close()
        self._start_thread(self._serve_plant, "pil-plant")
        self._warm_up()
        self._pty = open_pty()
        self._start_thread(self._bridge, "pil-usart1")

    def _start_thread(self, target: Callable[[], None], name: str) -> None:
        thread = threading.Thread(target=target, name=name, daemon=True)
        thread.start()
        self._threads.append(thread)

    def _warm_up(self) -> None:
        """One Sync through USART1 before the host can connect, its answers dropped.

        QEMU translates guest code on its first run: the first Sync (the RX interrupt,
        the latch's plant exchange, five frames encoded and sent) took 13.4 ms, the
        later ones 4.3 (medians of 8 fresh cards, load average 12; docs/porting.md), and
        a host trips on two late feedbacks in a row. A chip has no such first time. The
        card answers any Sync (PROTOCOL.md §3.2, §5) and the plant latches for it
        (seq 0xFFFF, never logged: the tap is not running yet)."""
        sock = self._card_sock
        assert sock is not None
        if not self.wait_started(_CONNECT_S):
            return  # the card is not up: the host will find out
        deframer = Deframer("pil-warm-up")
        sync = encode_frame(*encode(Sync(0xFFFF), self._node_id))
        feedback_time_id = int(MessageId.FEEDBACK_TIME) << 4 | self._node_id
        sock.sendall(sync.replace(b"\0", b"\0\0"))
        deadline = time.monotonic() + _CONNECT_S
        while time.monotonic() < deadline:
            r, _, _ = select.select([sock], [], [], 0.1)
            if r:
                chunk = sock.recv(4096)
                if not chunk or any(a == feedback_time_id for a, _ in deframer.feed(chunk)):
                    return

    def _qemu_error(self) -> str:
        proc = self._proc
        if proc is None or proc.poll() is None:
            return "no connection within 10 s"
        err = proc.stderr.read().decode(errors="replace").strip() if proc.stderr else ""
        return f"exit {proc.returncode}: {err.splitlines()[0] if err else 'no message'}"

    def _serve_plant(self) -> None:
        rx, tx = self._to_plant, self._from_plant
        assert rx is not None and tx is not None
        try:
            while True:
                r, _, _ = select.select([rx, self._stop_r], [], [])
                if self._stop_r in r:
                    return
                try:
                    chunk = os.read(rx, 4096)
                except BlockingIOError:
                    continue
                answer = self.plant.feed(chunk)
                if answer:
                    os.write(tx, answer)  # one write: the image reads it whole
        except OSError as err:
            if not self._closed:
                self.error = err

    def _bridge(self) -> None:
        sock, pty = self._card_sock, self._pty
        assert sock is not None and pty is not None
        to_card, from_card = Deframer("pil-host"), Deframer("pil-card")
        master = pty.master_fd
        try:
            while True:
                r, _, _ = select.select([sock.fileno(), master, self._stop_r], [], [])
                if self._stop_r in r:
                    return
                if master in r:
                    try:
                        chunk = os.read(master, 4096)
                    except BlockingIOError:
                        chunk = b""
                    if chunk:
                        sock.sendall(chunk.replace(b"\0", b"\0\0"))  # the mux's escape
                        self._tap_frames("rx", to_card, chunk)
                if sock.fileno() in r:
                    chunk = sock.recv(4096)
                    if not chunk:
                        return
                    if pty.backlog_bytes() > _BACKLOG_MAX:
                        self.tx_dropped += len(chunk)  # nobody reads: drop, as a cable
                    else:
                        os.write(master, chunk)
                    self._tap_frames("tx", from_card, chunk)
        except OSError as err:
            if not self._closed:
                self.error = err

    def _tap_frames(self, direction: str, deframer: Deframer, chunk: bytes) -> None:
        tap = self._tap
        if tap is None:
            return
        t_s = self.plant.time_s
        for arb_id, data in deframer.feed(chunk):
            tap(direction, t_s, arb_id, data)

    @property
    def running(self) -> bool:
        """True while QEMU runs."""
        return self._proc is not None and self._proc.poll() is None

    def close(self) -> None:
        """Kill QEMU, stop the threads, close the pty and sockets. Idempotent."""
        if self._closed:
            return
        self._closed = True
        proc = self._proc
        if proc is not None and proc.poll() is None:
            proc.kill()
        if proc is not None:
            try:
                proc.wait(timeout=5.0)
            except subprocess.TimeoutExpired:  # pragma: no cover - SIGKILL ignored
                _log.error("%s (pid %d) did not exit after SIGKILL", QEMU, proc.pid)
            if proc.stderr is not None:
                proc.stderr.close()
        os.write(self._stop_w, b"x")
        for thread in self._threads:
            thread.join(timeout=2.0)
        if self._card_sock is not None:
            self._card_sock.close()
        for fd in (self._to_plant, self._from_plant):
            if fd is not None:
                os.close(fd)
        if self._pty is not None:
            self._pty.close()
        os.close(self._stop_r)
        os.close(self._stop_w)
        shutil.rmtree(self._dir, ignore_errors=True)

    def __enter__(self) -> PilCard:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def wait_started(self, timeout_s: float = 20.0) -> bool:
        """Wait until the card has started (its tick exchanges with the plant: USART1 is
        up, bytes sent before are lost as on a real card); True if within ``timeout_s``."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if self.plant.ticks_seen > 0:
                return True
            time.sleep(0.01)
        return False
