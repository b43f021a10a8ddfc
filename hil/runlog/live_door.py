"""The live view's front door, a process of its own: caps the Foxglove clients.

foxglove-sdk 0.30's server has no limit on its clients and no hook to refuse one, so
:class:`hil.runlog.live.LiveView` starts the SDK's server on an ephemeral loopback port
and this process on the address the user asked for. It accepts each connection, forwards
up to ``max_clients`` of them at a time to the SDK's server, byte for byte in both
directions, and answers any more with ``HTTP/1.1 503`` (a WebSocket client reports the
status). It is a process, not threads of the run's, so that forwarding never holds the
run's GIL: a forwarding thread that held it while the OS preempted it kept the loop's
thread waiting (docs/benchmark.md, "Live view with many clients").

    python -m hil.runlog.live_door HOST PORT TARGET_HOST TARGET_PORT MAX_CLIENTS

Standard library only. Its stdout is one line per event, for the view: ``port N`` once
listening (or ``error MESSAGE`` and exit 1), then ``served ADDR``, ``refused ADDR`` and
``left ADDR``. It ends when its stdin closes (the view closed, or the run died).
"""

from __future__ import annotations

import socket
import sys
import threading

__all__ = ["REFUSAL", "main"]

REFUSAL = (
    b"HTTP/1.1 503 Service Unavailable\r\nContent-Type: text/plain\r\n"
    b"Content-Length: 40\r\nConnection: close\r\n\r\n"
    b"hil live view: too many clients (cap).\r\n"
)

_lock = threading.Lock()


def _say(line: str) -> None:
    with _lock:
        sys.stdout.write(line + "\n")
        sys.stdout.flush()


def _pump(src: socket.socket, dst: socket.socket, done: threading.Event) -> None:
    buf = bytearray(1 << 16)
    view = memoryview(buf)
    try:
        while True:
            n = src.recv_into(buf)
            if not n:
                break
            dst.sendall(view[:n])
    except OSError:
        pass
    for sk in (src, dst):
        try:
            sk.shutdown(socket.SHUT_RDWR)
        except OSError:
            pass
    done.set()


def _serve(
    conn: socket.socket, target: tuple[str, int], name: str, slots: threading.Semaphore
) -> None:
    try:
        upstream = socket.create_connection(target, timeout=5.0)
        upstream.settimeout(None)
    except OSError as err:
        _say(f"left {name} (cannot reach the server: {err})")
        conn.close()
        slots.release()
        return
    for sk in (conn, upstream):
        sk.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
    done = threading.Event()
    back = threading.Thread(target=_pump, args=(upstream, conn, done), daemon=True)
    back.start()
    _pump(conn, upstream, threading.Event())
    back.join()
    conn.close()
    upstream.close()
    slots.release()
    _say(f"left {name}")


def main(argv: list[str] | None = None) -> int:
    """The door (see the module docstring)."""
    args = sys.argv[1:] if argv is None else argv
    host, port, target_host, target_port, max_clients = args
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    sock = socket.socket(family, socket.SOCK_STREAM)
    try:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        sock.bind((host, int(port)))
        sock.listen(16)
    except OSError as err:
        _say(f"error {err.strerror or err}")
        return 1
    _say(f"port {sock.getsockname()[1]}")
    slots = threading.Semaphore(int(max_clients))
    target = (target_host, int(target_port))

    def accept() -> None:
        while True:
            try:
                conn, addr = sock.accept()
            except OSError:
                return
            name = f"{addr[0]}:{addr[1]}"
            if not slots.acquire(blocking=False):
                try:
                    conn.sendall(REFUSAL)
                    conn.shutdown(socket.SHUT_WR)
                except OSError:
                    pass
                conn.close()
                _say(f"refused {name}")
                continue
            _say(f"served {name}")
            threading.Thread(target=_serve, args=(conn, target, name, slots), daemon=True).start()

    threading.Thread(target=accept, daemon=True).start()
    sys.stdin.read()  # until the view closes it (or dies)
    sock.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
