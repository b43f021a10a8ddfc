"""The live display and the summary a person reads (hil.cli.ui)."""

from __future__ import annotations

from types import SimpleNamespace

from rich.console import Console

from hil.cli.ui import LiveStatus, print_summary, run_console
from hil.control.loop import LoopStatus, RunSummary


def _text(renderable: object) -> str:
    console = Console(width=120, record=True)
    console.print(renderable)
    return console.export_text()


def test_the_live_display_names_the_run_and_gives_units() -> None:
    opts = SimpleNamespace(rig="single", controller="pidnnc", backend="can0", duration_s=30.0)
    st = LoopStatus(
        k=400,
        t_s=2.0,
        y=(0.0123, -0.0456),
        u=1.25,
        late_us=87.0,
        missed=3,
        phase="waiting",
        drive_on=False,
        missed_feedback=2,
        last_event="phase: waiting: ...",
    )
    text = _text(LiveStatus(Console(), opts).render(st))
    for part in (
        "rig single · controller pidnnc · backend can0",
        "waiting · drive off",
        "t =    2.00 s ·   28.0 s left · cycle 400",
        "x = +0.0123 m  θ1 = -0.0456 rad",
        "u = +1.250 m/s²",
        "late    87 µs · missed deadlines 3 · missed feedback (held) 2",
        "last event  phase: waiting: ...",
        "space or q: drive off at once",
    ):
        assert part in text, (part, text)


def test_the_summary_shows_the_phases() -> None:
    summary = RunSummary(cycles=100, duration_s=0.5, rms_theta_rad=(0.01,))
    summary.events = [
        {"t": 0.0, "kind": "phase", "message": "swing-up: energy-based ..."},
        {"t": 6.355, "kind": "phase", "message": "balance: caught ..."},
    ]
    result = SimpleNamespace(summary=summary, backend="vcan", log_path="x.mcap")
    console = Console(width=120, record=True)
    print_summary(console, result)
    text = console.export_text()
    assert "swing-up at 0.00 s → balance at 6.36 s" in text
    assert "RMS θ1 (balancing)" in text


def test_the_live_display_warns_before_the_loop_health_trips() -> None:
    opts = SimpleNamespace(rig="single", controller="pidnnc", backend="vcan", duration_s=30.0)
    quiet = LoopStatus(k=1, t_s=0.005, y=(0.0, 0.0), u=0.0, late_us=10.0, missed=0)
    assert "warning" not in _text(LiveStatus(Console(), opts).render(quiet))
    st = LoopStatus(
        k=400,
        t_s=2.0,
        y=(0.0, 0.0),
        u=0.0,
        late_us=4000.0,
        missed=30,
        health_warning="loop falling behind: 22/40 late slots in 1 s",
    )
    text = _text(LiveStatus(Console(), opts).render(st))
    assert "warning  loop falling behind: 22/40 late slots in 1 s" in text, text


def test_a_new_loop_health_warning_is_drawn_at_once() -> None:
    opts = SimpleNamespace(rig="single", controller="lqr", backend="vcan", duration_s=30.0)
    drawn: list[str] = []
    view = LiveStatus(Console(), opts)
    view._live.update = lambda renderable, refresh=False: drawn.append(_text(renderable))  # type: ignore[method-assign]
    base = {"y": (0.0, 0.0), "u": 0.0, "late_us": 10.0, "missed": 0}
    view.update(LoopStatus(k=0, t_s=0.0, **base))  # the first redraw
    view.update(LoopStatus(k=20, t_s=0.1, **base))  # within 0.25 s: not drawn
    view.update(LoopStatus(k=40, t_s=0.2, health_warning="loop falling behind", **base))
    assert len(drawn) == 2 and "loop falling behind" in drawn[-1]


def _summary_lines(console: Console, log_path: str) -> str:
    summary = RunSummary(cycles=100, duration_s=0.5, rms_theta_rad=(0.01, -0.02))
    summary.stop_kind, summary.stop_message = "limit", "x = 0.31 m beyond the soft limit ±0.3 m"
    result = SimpleNamespace(
        summary=summary, backend="vcan: simulated single rig, lockstep", log_path=log_path
    )
    print_summary(console, result)
    return console.export_text(styles=True)  # colours and styles, as a terminal has them


def test_hil_runs_console_prints_the_summary_as_rich_does_without_emoji_codes() -> None:
    def console(**options: object) -> Console:
        return Console(
            width=100, record=True, force_terminal=True, color_system="truecolor", **options
        )  # type: ignore[arg-type]

    ours = run_console()
    assert ours._emoji is False  # the one difference from rich's default console
    theirs = _summary_lines(console(), "runs/x.mcap")
    assert _summary_lines(console(emoji=False), "runs/x.mcap") == theirs
    assert "\x1b[" in theirs  # styles were compared too
    text = _summary_lines(console(emoji=False), "runs/:fire:.mcap")
    assert "runs/:fire:.mcap" in text and "🔥" not in text  # a path as it is
