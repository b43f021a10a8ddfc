"""What the 3D scene (``/rig/scene``, hil/runlog/scene.py) costs per cycle: the recorder
with and without it, side by side in one run.

A lockstep run of the rig is made first (its log, without the scene); its per-cycle
messages are then written again, cycle by cycle in the loop's order (``/feedback``,
``/controller``, ``/command``, ``/timing``, ``/sim/truth``, ``/can/rx``, ``/can/tx``),
into two recorders at once: one without the scene and one with it (``attach_scene``, as
``hil run`` does). Which of the two writes a cycle first alternates, and each cycle's
writes are timed for each recorder, so both see the same machine at the same moments. The
clock is the thread's CPU time (``time.thread_time_ns``, ``--clock cpu``) unless told
(``--clock wall``: ``time.perf_counter_ns``, which also counts the time other processes
of a shared machine had the CPU). The scene's whole cost is in those writes: it is drawn from
what the recorder is given, after the cycle's command is out.

Printed: per recorder, the median, mean and p99 of the time per cycle, the median over
the cycles that drew a scene (1 in 8 at 25 per second), and the file's size per second
of run. ``--whole N``: then N whole lockstep runs (``run_once``) with and N without the
scene, alternating, and the process's CPU time per simulated second of each. Last, one
scene update's parts (``timeit``, best of 5): building its objects, and writing it to an
MCAP file the two ways foxglove-sdk offers: ``SceneUpdateChannel.log(update)`` and, as the
recorder does, ``update.encode()`` logged as bytes on a channel with the type's schema.
Usage::

    python tools/bench_scene.py [--rig single|double] [--duration S] [--repeats N]
                                [--clock cpu|wall] [--whole N]
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from pathlib import Path
from typing import Any

from hil.rig.config import load_rig
from hil.run.runner import RunOptions, run_once
from hil.runlog.mcap_read import read_run
from hil.runlog.recording import McapRecorder
from hil.runlog.scene import RigGeometry, attach_scene, rig_entity

CYCLE_TOPICS = (
    "/feedback",
    "/controller",
    "/command",
    "/timing",
    "/sim/truth",
    "/can/rx",
    "/can/tx",
)


def _cycles(path: Path) -> list[list[tuple[str, int, dict[str, Any]]]]:
    """The run's per-cycle messages, by cycle, in the loop's order within a cycle."""
    log = read_run(path)
    by_k: dict[int, list[tuple[str, int, dict[str, Any]]]] = {}
    for topic in CYCLE_TOPICS:
        for message in log.topic(topic):
            payload = dict(message)
            t_ns = payload.pop("log_time_ns")
            by_k.setdefault(payload["k"], []).append((topic, t_ns, payload))
    return [by_k[k] for k in sorted(by_k)]


def _p99(values: list[float]) -> float:
    return statistics.quantiles(values, n=100)[98]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--rig", default="single")
    parser.add_argument("--duration", type=float, default=30.0, help="run length, s")
    parser.add_argument("--repeats", type=int, default=3, help="passes over the run")
    parser.add_argument("--clock", choices=("cpu", "wall"), default="cpu")
    parser.add_argument("--whole", type=int, default=0, help="whole runs of each variant")
    args = parser.parse_args()
    clock = time.thread_time_ns if args.clock == "cpu" else time.perf_counter_ns
    rig = load_rig(args.rig)
    with tempfile.TemporaryDirectory() as tmp:
        source = Path(tmp) / "source.mcap"
        run_once(
            RunOptions(
                rig=args.rig,
                duration_s=args.duration,
                lockstep=True,
                log_path=source,
                scene=False,
            )
        )
        cycles = _cycles(source)
        times: dict[str, list[float]] = {"without": [], "with": []}
        drew: list[bool] = []
        sizes: dict[str, list[int]] = {"without": [], "with": []}
        for repeat in range(args.repeats):
            paths = {name: Path(tmp) / f"{name}-{repeat}.mcap" for name in times}
            with (
                McapRecorder(paths["without"]) as plain,
                McapRecorder(paths["with"]) as scened,
            ):
                drawer = attach_scene(scened, RigGeometry.of_rig(rig))
                order = ((plain, "without"), (scened, "with"))
                for i, cycle in enumerate(cycles):
                    before = drawer.updates
                    for rec, name in order if i % 2 == 0 else order[::-1]:
                        t0 = clock()
                        for topic, t_ns, payload in cycle:
                            rec.write(topic, t_ns, payload)
                        times[name].append((clock() - t0) / 1000.0)
                    drew.append(drawer.updates > before)
            for name, path in paths.items():
                sizes[name].append(path.stat().st_size)
    n = len(cycles)
    print(
        f"{args.rig} rig, {n} cycles ({args.duration:g} s lockstep) x {args.repeats} passes; "
        f"the recorder's writes per cycle, us ({args.clock} time):"
    )
    print(f"{'':9} {'median':>8} {'mean':>8} {'p99':>8} {'median, scene cycles':>21} {'kB/s':>7}")
    for name, values in times.items():
        scene_cycles = [v for v, d in zip(values, drew, strict=True) if d]
        kb_s = statistics.mean(sizes[name]) / 1000.0 / args.duration
        print(
            f"{name:9} {statistics.median(values):8.1f} {statistics.mean(values):8.1f} "
            f"{_p99(values):8.1f} {statistics.median(scene_cycles):21.1f} {kb_s:7.1f}"
        )
    extra = statistics.mean(times["with"]) - statistics.mean(times["without"])
    print(
        f"the scene's cost: {extra:+.1f} us per cycle on average ({sum(drew) // args.repeats}"
        f" cycles of {n} drew one)"
    )
    if args.whole:
        _whole(args.rig, args.duration, args.whole)
    _parts(RigGeometry.of_rig(rig))


def _parts(geometry: RigGeometry) -> None:
    """One update's parts, us: build, typed channel's log, encode + bytes."""
    import timeit

    import foxglove
    import foxglove.channels
    from foxglove.messages import SceneUpdate

    n_links = len(geometry.link_lengths_m)
    thetas, lengths = [0.02] * n_links, geometry.link_lengths_m

    def build() -> SceneUpdate:
        return SceneUpdate(entities=[rig_entity("measured", 0.01, thetas, lengths, 5)])

    update = build()
    with tempfile.TemporaryDirectory() as tmp:
        context = foxglove.Context()
        writer = foxglove.open_mcap(str(Path(tmp) / "parts.mcap"), context=context)
        typed = foxglove.channels.SceneUpdateChannel("/typed", context=context)
        raw = foxglove.Channel(
            "/bytes",
            schema=SceneUpdate.get_schema(),
            message_encoding="protobuf",
            context=context,
        ).base
        parts = {
            "build the update's objects": build,
            "SceneUpdateChannel.log(update)": lambda: typed.log(update, log_time=5),
            "encode() + log the bytes": lambda: raw.log(update.encode(), 5),
        }
        for name, fn in parts.items():
            best = min(timeit.repeat(fn, number=2000, repeat=5)) / 2000 * 1e6
            print(f"one measured update, {name}: {best:.1f} us")
        writer.close()


def _whole(rig: str, duration_s: float, n: int) -> None:
    """Whole lockstep runs with and without the scene, alternating: CPU s per simulated s."""
    cpu: dict[bool, list[float]] = {True: [], False: []}
    with tempfile.TemporaryDirectory() as tmp:
        for i in range(n):
            for scene in (True, False) if i % 2 == 0 else (False, True):
                opts = RunOptions(
                    rig=rig,
                    duration_s=duration_s,
                    lockstep=True,
                    log_path=Path(tmp) / f"{i}-{scene}.mcap",
                    scene=scene,
                )
                t0 = time.process_time()
                run_once(opts)
                cpu[scene].append((time.process_time() - t0) / duration_s)
    for scene, values in cpu.items():
        runs = ", ".join(f"{v:.3f}" for v in values)
        print(
            f"whole run_once, {'with' if scene else 'without'} the scene: "
            f"{statistics.median(values):.3f} CPU s per simulated s (median; {runs})"
        )


if __name__ == "__main__":
    main()
