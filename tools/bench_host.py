"""The host driver's own CPU time a lockstep cycle (issue #24), for several trees side by side.

    python tools/bench_host.py TREE [TREE ...] [--rounds 5] [--cycles 3000]

What a cycle of ``hil run --backend vcan --lockstep`` costs the host's card, and nothing
else: ``sync(k)``, ``read_feedback(k)`` (the four AxisFeedback frames and the FeedbackTime,
decoded to SI), ``command(k, u)``, with the loop's frame tap
(:class:`hil.control.frames.FrameCollector`; "no tap": without one), on the in-process bus
of ``vcan``. The peer in the host's thread replays feedback sets built before the timing
starts, so the simulated card's own work is left out, but not the bus's: a tree with
:mod:`drivers.local_card` gets a :class:`LocalCard` on the tuple link (the peer answers with
one ``send_many``), an older one a :class:`CanCard` on its python-can ``LocalBus`` (the
peer sends a :class:`can.Message` a frame, as its SimCanNode did).

Each tree runs in a fresh process (``PYTHONPATH=TREE``, the editable install's finder
masked, as ``tools/bench_compare.py`` does); the trees take turns within each round.
Prints the median over the rounds of each tree's thread CPU µs a cycle and its ratio to
the first tree's.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
from pathlib import Path

_CHILD = r"""
import sys
def _not_editable(hook):
    return not getattr(hook, "__module__", "").startswith("__editable__")
sys.meta_path[:] = [f for f in sys.meta_path if _not_editable(type(f)) and _not_editable(f)]
sys.path_hooks[:] = [h for h in sys.path_hooks if _not_editable(h)]
sys.path_importer_cache.clear()
import json, math, time
from pathlib import Path
import hil
assert Path(hil.__file__).resolve().parents[1] == Path(sys.argv[1]).resolve(), hil.__file__
from drivers.local_bus import local_bus_pair
from drivers.types import AxisConfig
from firmware_protocol import encode
from firmware_protocol import messages as m
from hil.control.frames import FrameCollector
try:
    from drivers.local_card import LocalCard
    LINK = True
except ImportError:  # a tree before the tuple link: CanCard on a python-can LocalBus
    import can
    from drivers.can_card import CanCard
    LINK = False
N = int(sys.argv[2])
AXES = [AxisConfig("x", "m", 40000.0, 500), AxisConfig("theta", "rad", 4096 / (2 * math.pi))]
SYNC_ID = m.MessageId.SYNC << 4 | 1

def feedback_sets(n):
    out = []
    for k in range(n):
        seq = k & 0xFFFF
        frames = []
        for a in range(m.AXIS_COUNT):
            count = 1000 + 7 * k * (a + 1)
            status = m.StatusFlags(a == 0)  # axis 0's drive enabled
            frames.append(encode(m.AxisFeedback(a, count, seq, status, m.FaultCode.NONE), 1))
        frames.append(encode(m.FeedbackTime(seq, 1000 + 5000 * k, 7, m.CardState.RUNNING), 1))
        if not LINK:
            frames = [can.Message(arbitration_id=i, data=d, is_extended_id=False)
                      for i, d in frames]
        out.append(frames)
    return out

class Replay:
    # answers each Sync with the next prepared set, in the host's thread
    def __init__(self, end, sets):
        self.end, self.sets, self.i = end, sets, 0
    def poll(self):
        end = self.end
        while (frame := end.recv(0.0)) is not None:
            if (frame[0] if LINK else frame.arbitration_id) == SYNC_ID:
                answer = self.sets[self.i]
                self.i += 1
                if LINK:
                    end.send_many(answer)
                else:
                    for msg in answer:
                        end.send(msg)

def one(tapped):
    card_end, host_end = local_bus_pair("bench")
    peer = Replay(card_end, feedback_sets(N + 20))
    frames = FrameCollector()
    tap = frames.tap if tapped else None
    if LINK:
        card = LocalCard(host_end, AXES, peer=peer, tap=tap)
    else:
        card = CanCard(host_end, AXES, peer=peer, tap=tap)
    rx, tx = frames._rx, frames._tx
    try:
        for k in range(20):  # warm-up
            card.sync(k); card.read_feedback(k, 0.01); card.command(k, 0.5); rx.clear(); tx.clear()
        t0 = time.thread_time()
        for k in range(20, N + 20):
            card.sync(k)
            card.read_feedback(k, 0.01)
            card.command(k, 0.5)
            rx.clear()
            tx.clear()
        return (time.thread_time() - t0) / N * 1e6
    finally:
        card.close()
        card_end.shutdown()

print(json.dumps({"tap": one(True), "no tap": one(False), "link": LINK}))
"""


def measure(tree: Path, cycles: int) -> dict[str, float]:
    """One child process's figures for ``tree``."""
    env = dict(os.environ, PYTHONPATH=str(tree))
    env.pop("PYTHONDONTWRITEBYTECODE", None)  # as an installed hil runs: bytecode cached
    out = subprocess.run(
        [sys.executable, "-c", _CHILD, str(tree), str(cycles)],
        capture_output=True,
        text=True,
        env=env,
        cwd=tree,  # (the child's sys.path[0] is its working directory)
        timeout=600,
        check=False,
    )
    if out.returncode != 0:
        sys.exit(f"{tree}: {out.stderr.strip().splitlines()[-1:]}")
    result: dict[str, float] = json.loads(out.stdout.strip().splitlines()[-1])
    return result


def main(argv: list[str] | None = None) -> int:
    """Run the interleaved rounds and print the table."""
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("trees", nargs="+", type=Path)
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--cycles", type=int, default=3000)
    args = ap.parse_args(argv)
    figures: dict[Path, dict[str, list[float]]] = {t: {"tap": [], "no tap": []} for t in args.trees}
    kinds: dict[Path, str] = {}
    for _ in range(args.rounds):
        for tree in args.trees:
            got = measure(tree, args.cycles)
            kinds[tree] = "LocalCard, tuple link" if got["link"] else "CanCard, python-can LocalBus"
            for key in ("tap", "no tap"):
                figures[tree][key].append(got[key])
    base = {key: statistics.median(figures[args.trees[0]][key]) for key in ("tap", "no tap")}
    print(f"host driver, thread CPU µs a lockstep cycle, median of {args.rounds} rounds")
    print(f"{'tree':40} {'with tap':>10} {'ratio':>7} {'no tap':>10} {'ratio':>7}  card")
    for tree in args.trees:
        tap = statistics.median(figures[tree]["tap"])
        bare = statistics.median(figures[tree]["no tap"])
        print(
            f"{tree!s:40} {tap:10.1f} {tap / base['tap']:6.2f}x {bare:10.1f} "
            f"{bare / base['no tap']:6.2f}x  {kinds[tree]}"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
