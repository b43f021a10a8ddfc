"""The recorder's own cost per message, beside foxglove-sdk's writer with orjson alone.

    python tools/bench_recorder.py [--rig single] [--seconds 10] [--rounds 7]
    PYTHONPATH=/path/to/checkout python tools/bench_recorder.py   # another tree's recorder

The messages of one lockstep run (``run_once`` on ``vcan``, every topic, as the loop
hands them to its recorder) are captured in memory, then written again and again, the
variants taking turns round after round (the median over the rounds; CPU time of the
thread, ``time.thread_time``):

* **hil**: ``McapRecorder.write`` (or ``write_shaped``, where the loop uses it) of each
  message as the loop gave it;
* **peer**: foxglove-sdk's writer with orjson and nothing else: ``orjson.dumps`` of the
  payload already as the file holds it (``hil.runlog.topics.file_shape`` and
  ``sanitize_json``, applied before the timing) and ``channel.log`` of the bytes;
* **sdk**: ``channel.log`` of bytes encoded before the timing (the writer alone).

All three write through the same writer options (zstd level 1, 1 MiB chunks, no
compression threads) to a file each; no flush is timed (the recorder's interval is set
beyond the run, the events topics are left out: they flush at once by design and are a
handful a run). The recorder's work beyond the peer (hil - peer) is what the lean
recorder cuts: shaping, checks, the flush policy, the channel lookup.

Kept to interfaces older trees have (``McapRecorder(path, flush_interval_s=...)``,
``write``, ``file_shape``), so that the same tool measures another checkout's recorder.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
import time
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import foxglove
import orjson
from foxglove.mcap import MCAPCompression, MCAPWriteOptions

from hil.run.runner import RunOptions, run_once
from hil.runlog.recording import McapRecorder, sanitize_json
from hil.runlog.topics import file_shape, spec_for

Message = tuple[str, int, Any, bool]  # topic, ns, payload, through write_shaped
SKIPPED = frozenset({"/events", "/sim/events"})


class Capture:
    """A run recorder that keeps every message (the loop never changes a payload it has
    handed over) and drops the metadata."""

    def __init__(self, shaped: bool) -> None:
        self.messages: list[Message] = []
        if shaped:  # the loop then hands its file-shaped payloads to write_shaped
            self.write_shaped = self._keep_shaped

    def write(self, topic: str, log_time_ns: int, payload: Any) -> None:
        """Keep the message."""
        self.messages.append((topic, log_time_ns, payload, False))

    def _keep_shaped(self, topic: str, log_time_ns: int, payload: Any) -> None:
        self.messages.append((topic, log_time_ns, payload, True))

    def metadata(self, name: str, data: Mapping[str, str]) -> None:
        """Nothing: not timed."""

    def __enter__(self) -> Capture:
        return self

    def __exit__(self, *exc: object) -> None:
        return None


def capture(rig: str, seconds: float) -> list[Message]:
    """The messages of one lockstep run, the event topics left out."""
    cap = Capture(hasattr(McapRecorder, "write_shaped"))
    opts = RunOptions(backend="vcan", rig=rig, lockstep=True, duration_s=seconds)
    res = run_once(opts, recorder=cap)  # type: ignore[arg-type]
    if res.error is not None:
        raise SystemExit(f"the {rig} run failed: {res.error!r}")
    return [m for m in cap.messages if m[0] not in SKIPPED]


def _options() -> MCAPWriteOptions:
    return MCAPWriteOptions(
        compression=MCAPCompression.Zstd,
        compression_level=1,
        compression_threads=0,
        chunk_size=1024 * 1024,
    )


def time_hil(messages: list[Message], path: Path) -> float:
    """Thread CPU seconds of ``McapRecorder.write`` over the messages."""
    with McapRecorder(path, flush_interval_s=1e9) as rec:
        write = rec.write
        shaped = getattr(rec, "write_shaped", write)
        t0 = time.thread_time()
        for topic, ns, payload, as_shaped in messages:
            (shaped if as_shaped else write)(topic, ns, payload)
        return time.thread_time() - t0


def _channels(messages: list[Message], context: foxglove.Context) -> dict[str, Any]:
    out = {}
    for topic, *_rest in messages:
        if topic not in out:
            spec = spec_for(topic)
            schema = foxglove.Schema(
                name=spec.schema_name, encoding="jsonschema", data=spec.schema_bytes()
            )
            out[topic] = foxglove.Channel(
                topic, schema=schema, message_encoding="json", context=context
            )
    return out


def time_peer(shaped: list[Message], path: Path, *, encoded: bool) -> float:
    """Thread CPU seconds of foxglove-sdk's writer over the file-shaped messages: with
    orjson's encode (``encoded`` False) or of bytes encoded beforehand (True)."""
    context = foxglove.Context()
    writer = foxglove.open_mcap(
        str(path), allow_overwrite=True, context=context, writer_options=_options()
    )
    try:
        channels = _channels(shaped, context)
        logs = [(channels[topic].log, ns, payload) for topic, ns, payload, _ in shaped]
        if encoded:
            data = [(log, ns, orjson.dumps(payload)) for log, ns, payload in logs]
            t0 = time.thread_time()
            for log, ns, raw in data:
                log(raw, log_time=ns)
            return time.thread_time() - t0
        dumps = orjson.dumps
        t0 = time.thread_time()
        for log, ns, payload in logs:
            log(dumps(payload), log_time=ns)
        return time.thread_time() - t0
    finally:
        writer.close()


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--rig", default="single", choices=("single", "double"))
    ap.add_argument("--seconds", type=float, default=10.0, help="simulated s of the run")
    ap.add_argument("--rounds", type=int, default=7, help="interleaved rounds (default 7)")
    args = ap.parse_args(argv)
    if args.rounds < 1 or not args.seconds > 0:
        ap.error("--rounds must be >= 1 and --seconds > 0")
    import hil

    print(
        f"hil from {Path(hil.__file__).resolve().parents[1]}; python "
        f"{sys.version.split()[0]}; load {os.getloadavg()[0]:.2f}"
    )
    messages = capture(args.rig, args.seconds)
    # What the file holds: the file shape, None and non-finite values out of objects.
    shaped = [(t, ns, sanitize_json(file_shape(t, ns, p)), s) for t, ns, p, s in messages]
    n = len(messages)
    per = {"hil": [], "peer": [], "sdk": []}  # type: dict[str, list[float]]
    with tempfile.TemporaryDirectory() as where:
        tmp = Path(where)
        for i in range(args.rounds + 1):  # the first round warms up, untimed
            hil_s = time_hil(messages, tmp / "hil.mcap")
            peer_s = time_peer(shaped, tmp / "peer.mcap", encoded=False)
            sdk_s = time_peer(shaped, tmp / "sdk.mcap", encoded=True)
            if i:
                per["hil"].append(hil_s / n * 1e6)
                per["peer"].append(peer_s / n * 1e6)
                per["sdk"].append(sdk_s / n * 1e6)
    med = {k: statistics.median(v) for k, v in per.items()}
    extra = [h - p for h, p in zip(per["hil"], per["peer"], strict=True)]
    print(f"{n} messages of a {args.seconds:g} s lockstep {args.rig} run, {args.rounds} rounds")
    print(f"{'variant':<44} {'us/msg':>8} {'x peer':>7}")
    rows = (
        ("hil: McapRecorder.write", med["hil"]),
        ("peer: orjson.dumps + foxglove channel.log", med["peer"]),
        ("sdk: channel.log of encoded bytes", med["sdk"]),
    )
    for label, value in rows:
        print(f"{label:<44} {value:8.2f} {value / med['peer']:7.2f}")
    print(f"{'hil - peer (the recorder own work)':<44} {statistics.median(extra):8.2f}")
    print(f"{'hil - sdk (all beyond the writer)':<44} {med['hil'] - med['sdk']:8.2f}")
    print(f"load {os.getloadavg()[0]:.2f} at the end")
    return 0


if __name__ == "__main__":
    sys.exit(main())
