"""foxglove-sdk's MCAP writer options: instructions a cycle and kB per second of run.

    python tools/bench_mcap_options.py RUN.mcap [--variant zstd1 lz4 none ...]

Replays every message of a run log (``hil run --lockstep --duration 3 --log RUN.mcap``)
through a fresh foxglove-sdk writer with each variant's ``MCAPWriteOptions`` (the
recorder's channels, schemas and file object, no Python encode: only the SDK's append),
once and three times over (log times shifted), each in its own process under
``valgrind --tool=callgrind``; the difference of the two counts over the cycles between is
the writer's instructions a 200 Hz cycle. The file size of the single replay over the run's
duration is its kB per second of run. Variants: ``zstd1`` (the recorder's default: zstd
level 1, 1 MiB chunks), ``lz4``, ``none`` (uncompressed), ``zstd1-chunkN`` (N KiB chunks),
``zstd1-noindex`` (no message indexes: Foxglove's indexed reader needs them),
``zstd1-nodatacrc`` (no data-section CRC). Prints only; needs ``valgrind``.
"""

from __future__ import annotations

import argparse
import os
import re
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PERIOD_S = 0.005
VARIANTS = ("zstd1", "lz4", "none", "zstd1-chunk256", "zstd1-noindex", "zstd1-nodatacrc")

_CHILD = r"""
import sys
from pathlib import Path
import foxglove
from foxglove.mcap import MCAPCompression, MCAPWriteOptions
from mcap.reader import make_reader
from hil.runlog.tail_file import TailFile
from hil.runlog.topic_writer import create_channel

run, variant, reps, out = sys.argv[1], sys.argv[2], int(sys.argv[3]), sys.argv[4]
options = dict(compression_threads=0, chunk_size=1024 * 1024)
zstd = dict(compression=MCAPCompression.Zstd, compression_level=1)
if variant == "lz4":
    options.update(compression=MCAPCompression.Lz4)
elif variant == "none":
    options.update(compression=None)
else:
    options.update(zstd)
    if variant.startswith("zstd1-chunk"):
        options.update(chunk_size=int(variant[len("zstd1-chunk"):]) * 1024)
    elif variant == "zstd1-noindex":
        options.update(emit_message_indexes=False)
    elif variant == "zstd1-nodatacrc":
        options.update(calculate_data_section_crc=False)
    elif variant != "zstd1":
        sys.exit(f"unknown variant {variant}")
messages, channels = [], {}
with open(run, "rb") as f:
    for schema, channel, message in make_reader(f).iter_messages():
        channels[channel.topic] = schema
        messages.append((channel.topic, message.log_time, message.data))
context = foxglove.Context()
file = TailFile(out)
writer = foxglove.open_mcap(file, context=context, writer_options=MCAPWriteOptions(**options))
logs = {
    topic: create_channel(
        context, topic, foxglove.Schema(name=s.name, encoding=s.encoding, data=s.data)
    ).log
    for topic, s in channels.items()
}
replay = [(logs[topic], data, t) for topic, t, data in messages]
span = messages[-1][1] - messages[0][1] + 5_000_000
for r in range(reps):
    shift = r * span
    for log, data, t in replay:
        log(data, t + shift)
writer.close()
file.close()
print(span)
"""


def _count(run: Path, variant: str, reps: int, out: Path) -> tuple[int, int]:
    env = {k: v for k, v in os.environ.items() if k != "PYTHONDONTWRITEBYTECODE"}
    env.update(PYTHONHASHSEED="0", PYTHONPATH=str(ROOT))
    valgrind = ["valgrind", "--tool=callgrind", "--callgrind-out-file=/dev/null"]
    proc = subprocess.run(
        [*valgrind, sys.executable, "-c", _CHILD, str(run), variant, str(reps), str(out)],
        env=env,
        capture_output=True,
        text=True,
        check=False,
    )
    found = re.findall(r"Collected : (\d+)", proc.stderr)
    if proc.returncode != 0 or not found:
        raise RuntimeError(f"{variant} x{reps} failed:\n{proc.stderr[-800:]}")
    return int(found[-1]), int(proc.stdout.split()[-1])


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("run", type=Path, help="a run log to replay")
    ap.add_argument("--variant", nargs="+", default=list(VARIANTS))
    args = ap.parse_args(argv)
    print("| writer options | Ir a cycle | kB per s of run |")
    print("|---|---|---|")
    with tempfile.TemporaryDirectory() as where:
        for variant in args.variant:
            once, span_ns = _count(args.run, variant, 1, Path(where) / "once.mcap")
            size = (Path(where) / "once.mcap").stat().st_size
            thrice, _ = _count(args.run, variant, 3, Path(where) / "thrice.mcap")
            cycles = 2 * span_ns / 1e9 / PERIOD_S
            kb_s = size / 1e3 / (span_ns / 1e9)
            print(f"| {variant} | {(thrice - once) / cycles:,.0f} | {kb_s:.1f} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
