"""Terminal output of the CLI: the live status display and the summary tables (rich)."""

from __future__ import annotations

import math
import time
from typing import Any

from rich.console import Console
from rich.table import Table

from hil.control.loop import NON_TRIP_EVENTS, LoopStatus


class LiveStatus:
    """The live display of ``hil run``, redrawn at most 4 times a second: the rig,
    controller and backend; the phase and the drive; the time left; the state and the
    command with their units; missed deadlines apart from held feedback; a loop-health
    warning when the loop nears a ``realtime_lost`` trip; the last event; the stop keys.

    Refreshing happens in the loop's thread right after a command was sent
    (``auto_refresh=False``), so no rendering thread competes with the loop.
    """

    def __init__(self, console: Console, opts: Any) -> None:
        from rich.live import Live  # (here: the summary table after a run needs none of it)

        self._console = console
        self._opts = opts
        self._live = Live(console=console, auto_refresh=False, transient=True)
        self._last = 0.0
        self._warned = False

    def start(self) -> None:
        """Show the display."""
        self._live.start()

    def stop(self) -> None:
        """Remove the display."""
        self._live.stop()

    def render(self, st: LoopStatus) -> Table:
        """The display for one status (a rich table)."""
        o = self._opts
        left = max(0.0, getattr(o, "duration_s", st.t_s) - st.t_s)
        table = Table.grid(padding=(0, 2))
        table.add_column(justify="right", style="bold")
        table.add_column()
        table.add_row(
            "hil run",
            f"rig {getattr(o, 'rig', '?')} · controller {getattr(o, 'controller', '?')} · "
            f"backend {getattr(o, 'backend', '?')}",
        )
        drive = "[green]ON[/green]" if st.drive_on else "[yellow]off[/yellow]"
        table.add_row("phase", f"[bold]{st.phase}[/bold] · drive {drive}")
        table.add_row("time", f"t = {st.t_s:7.2f} s · {left:6.1f} s left · cycle {st.k}")
        angles = "  ".join(f"θ{i + 1} = {v:+.4f} rad" for i, v in enumerate(st.y[1:]))
        table.add_row("state", f"x = {st.y[0]:+.4f} m  {angles}")
        table.add_row("command", f"u = {st.u:+.3f} m/s²")
        table.add_row(
            "timing",
            f"late {st.late_us:5.0f} µs · missed deadlines {st.missed} · "
            f"missed feedback (held) {st.missed_feedback}",
        )
        warning = getattr(st, "health_warning", "")
        if warning:  # before [safety]'s loop-health limits trip the run (realtime_lost)
            table.add_row("[bold red]warning[/bold red]", f"[bold red]{warning}[/bold red]")
        table.add_row("last event", st.last_event or "-")
        table.add_row("stop", "space or q: drive off at once and end the run · Ctrl-C")
        return table

    def update(self, st: LoopStatus) -> None:
        """Loop callback: redraw when 0.25 s have passed since the last redraw, and at
        once when a loop-health warning appears (it may come shortly before the trip)."""
        now = time.monotonic()
        warning = bool(getattr(st, "health_warning", ""))
        new_warning = warning and not self._warned
        self._warned = warning
        if now - self._last < 0.25 and not new_warning:
            return
        self._last = now
        self._live.update(self.render(st), refresh=True)


def run_console() -> Console:
    """The console of ``hil run``'s live display and summary. Without emoji codes: the
    summary shows a log path or a stop message as it is (``runs/:fire:.mcap`` stays that,
    not a flame), and rich's table of ~4 000 emoji names is not imported for it."""
    return Console(emoji=False)


def _fmt(v: float, spec: str) -> str:
    return "n/a" if v is None or (isinstance(v, float) and math.isnan(v)) else format(v, spec)


def print_summary(console: Console, result: Any) -> None:
    """The end-of-run table: max |x|, final x, RMS θ, events, lateness, missed deadlines."""
    s = result.summary
    table = Table(title="hil run summary", show_header=False)
    table.add_column("figure")
    table.add_column("value", justify="right")
    table.add_row("backend", result.backend)
    phases = [e for e in s.events if e["kind"] == "phase"]
    if phases:
        table.add_row(
            "phases",
            " → ".join(f"{e['message'].split(':')[0]} at {e['t']:.2f} s" for e in phases),
        )
    table.add_row("cycles", f"{s.cycles} ({s.duration_s:.2f} s)")
    table.add_row("max |x|", f"{_fmt(s.max_abs_x_m, '.4f')} m")
    table.add_row("final x", f"{_fmt(s.final_x_m, '+.4f')} m")
    for i, v in enumerate(s.rms_theta_rad):
        label = f"RMS θ{i + 1}" + (" (balancing)" if phases else "")
        table.add_row(label, f"{_fmt(v, '.5f')} rad")
    trips = [e for e in s.events if e["kind"] not in NON_TRIP_EVENTS]
    table.add_row("events", str(len(trips)) + (f" ({trips[0]['kind']})" if trips else ""))
    table.add_row("lateness p99 / max", f"{s.late_p99_us:.0f} / {s.late_max_us:.0f} µs")
    table.add_row("missed deadlines", str(s.missed_deadlines))
    table.add_row("missed feedback (held)", str(s.missed_feedback))
    if s.bus_errors:
        table.add_row("bus errors", str(s.bus_errors))
    table.add_row("compute median / p99", f"{s.compute_median_us:.1f} / {s.compute_p99_us:.1f} µs")
    table.add_row("saturated cycles", str(s.saturated_cycles))
    if getattr(s, "step_overruns", 0):
        table.add_row(
            "controller steps over budget",
            f"{s.step_overruns} (longest {s.step_max_us:.0f} µs)",
        )
    if s.eta_mode == "adaptive" and s.eta_bound_cycles:
        share = 100.0 * s.eta_capped_cycles / s.eta_bound_cycles
        table.add_row(
            "η cap bound (adaptive)",
            f"{s.eta_capped_cycles} of {s.eta_bound_cycles} cycles with a bound ({share:.0f} %)",
        )
    if s.stop_kind:
        table.add_row("stopped by", f"{s.stop_kind}: {s.stop_message}")
    table.add_row("log", str(result.log_path))
    console.print(table)


def closed_loop_poles_line(eigenvalues: list[list[float]], period_s: float) -> str:
    """The closed-loop poles of a design as continuous-time ``s = ln(z) / T`` (1/s), the
    model's prediction of how the loop moves: ``-a ± bj`` with the natural frequency."""
    import cmath

    parts = []
    seen: list[complex] = []
    for re, im in eigenvalues:
        z = complex(re, im)
        if z == 0 or any(abs(z.conjugate() - w) < 1e-12 for w in seen):
            continue
        seen.append(z)
        s = cmath.log(z) / period_s
        if abs(s.imag) > 1e-9:
            parts.append(f"{s.real:.3f} ± {abs(s.imag):.3f}j (ωn {abs(s):.3f})")
        else:
            parts.append(f"{s.real:.3f}")
    return "closed-loop poles s = ln(z)/T (1/s): " + ", ".join(parts)


def print_design(console: Console, report: dict[str, Any]) -> None:
    """``hil design`` output: K, closed-loop eigenvalues, PIDNNC initial weights."""
    table = Table(title=f"LQR design for rig '{report['rig']}' (T = {report['period_s']} s)")
    table.add_column("state")
    table.add_column("K", justify="right")
    for name, k in zip(report["states"], report["K"], strict=True):
        table.add_row(name, f"{k:+.4f}")
    console.print(table)
    console.print(
        "closed-loop |λ| (discrete): "
        + ", ".join(f"{abs(complex(*e)):.4f}" for e in report["eigenvalues"])
    )
    console.print(closed_loop_poles_line(report["eigenvalues"], report["period_s"]))
    w = Table(title="PIDNNC initial weights (w2j = position gains, w3j = velocity gains / T)")
    w.add_column("input j")
    w.add_column("w1j", justify="right")
    w.add_column("w2j", justify="right")
    w.add_column("w3j", justify="right")
    for j, name in enumerate(report["outputs"]):
        w.add_row(
            f"e{j + 1} = -{name}",
            f"{report['w1'][j]:.4f}",
            f"{report['w2'][j]:+.4f}",
            f"{report['w3'][j]:+.4f}",
        )
    console.print(w)
    for extra in report.get("notes", []):
        console.print(extra)
