"""The STM32F4 image of the C card firmware, run on QEMU's ``netduinoplus2`` (an
STM32F405) with its plant: a processor-in-the-loop (PIL) card.

* :func:`build_image` builds ``firmware_protocol/c/ports/stm32f4``'s PIL image with its
  Makefile and ``arm-none-eabi-gcc``, cached (like the host library of ``--firmware c``)
  under :func:`firmware_protocol.c_build.cache_dir`, named by a hash of the port's and
  the core's sources, so an edit is rebuilt by the next run.
* :class:`PilCard` starts ``qemu-system-arm`` with the image and semihosting, then the
  chain process (``python -m sim_backend.pil_chain``: one single-threaded loop that
  serves the image's plant link, two FIFOs in a temporary directory, QEMU's working
  directory, which the image opens by semihosting, with a
  :class:`sim_backend.pil_plant.PilPlant`, and bridges its USART1, the card's serial
  transport, through QEMU's mux chardev, which hands the USART the next received byte
  as soon as the guest has read the last one, to a pseudo-terminal that ``hil run
  --backend serial:PATH`` opens). The chain reports to this process what a log needs
  (every frame on USART1 for a tap, the truth of each latch, the card's events), which
  :attr:`PilCard.plant` (a :class:`sim_backend.pil_view.PilPlantView`) mirrors; it
  shares no GIL with this process, whose log writing, collections or stalls cannot
  hold it. QEMU and the chain are started with ``PR_SET_PDEATHSIG`` (they die with this
  process, even a SIGKILLed one) and ended by :meth:`PilCard.close` on every other path.

Without QEMU or the cross compiler, :class:`PilUnavailable` says which is missing.
"""

from __future__ import annotations

import contextlib
import fcntl
import functools
import hashlib
import logging
import marshal
import os
import pickle
import shutil
import socket
import subprocess
import sys
import tempfile
import threading
from pathlib import Path
from typing import Any, Final

from firmware_protocol.c_build import cache_dir, source_dir
from sim_backend import pil_chain
from sim_backend.params import SimParams
from sim_backend.pil_plant import PilPlant
from sim_backend.pil_view import FrameTap, PilPlantView
from sim_backend.pty_link import PtyLink, open_pty

__all__ = [
    "QEMU",
    "PilCard",
    "PilChainError",
    "PilUnavailable",
    "build_image",
    "port_dir",
]

_log = logging.getLogger(__name__)

QEMU: Final = "qemu-system-arm"
_CROSS_GCC: Final = "arm-none-eabi-gcc"
_MACHINE: Final = "netduinoplus2"
_CONNECT_S: Final = 10.0
_FIFOS: Final = ("pil-to-plant", "pil-from-plant")  # the image's names (plant_pil.c)
_CHAIN_START_S: Final = 10.0  # the chain process's start (imports) on a loaded machine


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


class PilChainError(RuntimeError):
    """The chain process (:mod:`sim_backend.pil_chain`) failed or exited."""


class PilCard:
    """The PIL card: QEMU running the image, the chain process (its plant and its
    USART1's bridge to a pty). Construct, :meth:`start`, :meth:`close` (or use it as a
    context manager).

    Args:
        params: the rig's simulation parameters (for the plant).
        node_id: the card's node id (the image is built for it).
        seed: encoder noise seed.
        initial_angle_rad: start angle of every link, rad.
        hold: hold the plant until the drive is first enabled.
        tap: ``tap(direction, t_s, arb_id, data)`` for every frame on USART1 ("rx": to
            the card, "tx": from it), with plant time, called in this process's thread
            that reads the chain's reports (a few ms after the frame passed).
        icount: QEMU's ``-icount`` argument (e.g. ``"shift=4,sleep=on"``), or None.
        trace: the chain records when each Sync left for QEMU and its FeedbackTime came
            back, its slow plant requests and its collections (:attr:`trace`, after
            :meth:`close`; tools/pil_trace.py).

    Raises:
        PilUnavailable: no QEMU, no cross compiler, a failed build, or QEMU did not
            start.
        ValueError: a bad initial state (as :class:`PilPlant`).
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
        trace: bool = False,
    ) -> None:
        qemu = shutil.which(QEMU)
        if qemu is None:
            raise PilUnavailable(
                f"--firmware qemu needs {QEMU} (Debian: apt-get install qemu-system-arm)"
            )
        self.image = build_image(node_id)
        # built here too for its checks (ValueError now, not in the chain) and its start
        initial = PilPlant(params, seed=seed, initial_angle_rad=initial_angle_rad, hold=hold)
        self.plant = PilPlantView(
            params,
            initial.truth(),
            control=self._send_control,
            alive=lambda: self.chain_alive,
            failed=self._chain_failed,
        )
        self._config: pil_chain.ChainConfig = {
            "params": params,
            "seed": seed,
            "initial_angle_rad": initial_angle_rad,
            "hold": hold,
            "node_id": node_id,
            "tap": tap is not None,
            "trace": trace,
        }
        self._qemu_path = qemu
        self._tap = tap
        self._icount = icount
        self._proc: subprocess.Popen[bytes] | None = None
        self._chain: subprocess.Popen[bytes] | None = None
        self._reader: threading.Thread | None = None
        self._ctl: int | None = None
        self._ctl_lock = threading.Lock()
        self._tokens = 0
        self._dir = tempfile.mkdtemp(prefix="hil-pil-")
        self._pty: PtyLink | None = None
        self._closed = False
        self.error: BaseException | None = None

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

    @property
    def chain_pid(self) -> int | None:
        """The chain process's id (:mod:`sim_backend.pil_chain`)."""
        return None if self._chain is None else self._chain.pid

    @property
    def chain_alive(self) -> bool:
        """True while the chain process runs (and reports)."""
        reader = self._reader
        return reader is not None and reader.is_alive()

    @property
    def trace(self) -> dict[str, Any] | None:
        """The chain's trace (``trace=True``), once it has ended: ``sync_s`` and
        ``answer_s`` (seq -> ``time.monotonic()`` when the Sync left for QEMU, when its
        FeedbackTime came back), ``slow_plant`` ((start, s) of plant requests over 1 ms),
        ``gc`` ((start, ms) of its collections), ``gc_max_ms``."""
        return self.plant.trace

    @property
    def tx_dropped(self) -> int:
        """Bytes of the card's the host did not read in time, dropped."""
        return int(self.plant.chain_status.get("tx_dropped", 0))

    def start(self) -> None:
        """Start QEMU, then the chain process; return once the chain has warmed the card
        up (one Sync of its own) and the host may connect.

        Raises:
            PilUnavailable: QEMU exited or did not connect within 10 s, or the chain
                process failed to start.
            OSError: no pty, FIFO, pipe or socket.
        """
        # The plant's FIFOs first, both ends held (O_RDWR never blocks on Linux), so
        # that QEMU's opens of them (the image's SYS_OPEN) return at once; the chain
        # process gets them, and this process closes its own.
        for name in _FIFOS:
            os.mkfifo(os.path.join(self._dir, name), 0o600)
        fds: list[int] = []
        card_sock: socket.socket | None = None
        try:
            fds.append(os.open(os.path.join(self._dir, _FIFOS[0]), os.O_RDWR | os.O_NONBLOCK))
            fds.append(os.open(os.path.join(self._dir, _FIFOS[1]), os.O_RDWR))
            card_sock = self._start_qemu()
            self._pty = open_pty()
            self._start_chain(card_sock.fileno(), *fds)
        except BaseException:
            self.close()
            raise
        finally:
            for fd in fds:
                os.close(fd)
            if card_sock is not None:
                card_sock.close()
        if not self.plant.wait(lambda: self.plant.ready, 2 * _CONNECT_S + _CHAIN_START_S):
            why = self.error or "no report within 30 s"
            self.close()
            raise PilUnavailable(f"the PIL chain process did not start: {why}")

    def _start_qemu(self) -> socket.socket:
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
        # which the chain doubles in every byte to the card: "0x00 0x00" is a 0x00.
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
                # QEMU dies with this process, also if it died before the prctl.
                preexec_fn=functools.partial(pil_chain.die_with_parent, os.getpid()),
            )
            try:
                sock, _ = listener.accept()
            except TimeoutError as err:
                raise PilUnavailable(f"{QEMU} did not connect: {self._qemu_error()}") from err
        finally:
            listener.close()
        return sock

    def _start_chain(self, sock_fd: int, rx_fd: int, tx_fd: int) -> None:
        assert self._pty is not None
        ctl_r, self._ctl = os.pipe()
        out_r, out_w = os.pipe()
        try:
            with contextlib.suppress(OSError):  # a larger report pipe where allowed
                fcntl.fcntl(out_w, fcntl.F_SETPIPE_SZ, pil_chain.OUT_MAX)
            fds = [ctl_r, out_w, sock_fd, rx_fd, tx_fd, self._pty.master_fd, self._pty.slave_fd]
            root = str(Path(pil_chain.__file__).resolve().parents[1])
            env = dict(os.environ)
            env["PYTHONPATH"] = os.pathsep.join(filter(None, [root, env.get("PYTHONPATH")]))
            self._chain = subprocess.Popen(
                [sys.executable, "-m", "sim_backend.pil_chain", str(os.getpid()), *map(str, fds)],
                pass_fds=fds,
                env=env,
                stdin=subprocess.DEVNULL,
                stdout=subprocess.DEVNULL,
            )
        except BaseException:
            os.close(out_r)
            raise
        finally:
            os.close(ctl_r)
            os.close(out_w)
        self._reader = threading.Thread(
            target=self._read_reports, args=(out_r,), name="pil-reports", daemon=True
        )
        self._reader.start()
        pil_chain.write_message(self._ctl, pickle.dumps(self._config))

    def _read_reports(self, fd: int) -> None:
        try:
            while (raw := pil_chain.read_message(fd)) is not None:
                self.plant.apply(marshal.loads(raw), self._tap)
        except (OSError, ValueError, EOFError) as err:
            self._chain_failed(f"its reports: {err}")
        finally:
            os.close(fd)
            chain = self._chain
            rc = None
            if chain is not None:
                with contextlib.suppress(subprocess.TimeoutExpired):
                    rc = chain.wait(timeout=5.0)
            self._chain_failed(f"it exited (code {rc})")
            self.plant.wake()

    def _chain_failed(self, why: str) -> None:
        if not self._closed and self.error is None:
            self.error = PilChainError(f"the PIL chain process: {why}")
            _log.error("%s", self.error)

    def _send_control(self, kind: int, value: int | None) -> int | None:
        """A control message to the chain (for CTL_SYNC, ``value`` is a new token,
        returned); None if the chain is gone."""
        with self._ctl_lock:
            if self._ctl is None:
                return None
            if value is None:
                self._tokens += 1
                value = self._tokens
            try:
                pil_chain.write_message(self._ctl, marshal.dumps((kind, value)))
            except OSError:
                return None
            return value

    def _qemu_error(self) -> str:
        proc = self._proc
        if proc is None or proc.poll() is None:
            return "no connection within 10 s"
        err = proc.stderr.read().decode(errors="replace").strip() if proc.stderr else ""
        return f"exit {proc.returncode}: {err.splitlines()[0] if err else 'no message'}"

    @property
    def running(self) -> bool:
        """True while QEMU and the chain process run."""
        return (
            self._proc is not None
            and self._proc.poll() is None
            and self._chain is not None
            and self._chain.poll() is None
        )

    def close(self) -> None:
        """Kill QEMU, end the chain process (its last reports read), close the pty.
        Idempotent."""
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
        with self._ctl_lock:
            if self._ctl is not None:
                os.close(self._ctl)  # end-of-file: the chain reports its last and exits
                self._ctl = None
        chain = self._chain
        if chain is not None:
            try:
                chain.wait(timeout=3.0)
            except subprocess.TimeoutExpired:
                _log.error("the PIL chain process (pid %d) did not exit: killed", chain.pid)
                chain.kill()
                chain.wait()
        if self._reader is not None:
            self._reader.join(timeout=5.0)
        if self._pty is not None:
            self._pty.close()
        shutil.rmtree(self._dir, ignore_errors=True)

    def __enter__(self) -> PilCard:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def wait_started(self, timeout_s: float = 20.0) -> bool:
        """Wait until the card has started (its tick exchanges with the plant: USART1 is
        up, bytes sent before are lost as on a real card); True if within ``timeout_s``."""
        return self.plant.wait(lambda: self.plant.ticks_seen > 0, timeout_s)
