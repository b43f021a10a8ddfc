"""Terminal output of the CLI: the live status display and the summary tables (rich)."""

from __future__ import annotations

import math
import time
from typing import Any

from rich.console import Console
from rich.live import Live
from rich.table import Table

from hil.control.loop import NON_TRIP_EVENTS, LoopStatus


class LiveStatus:
    """A live status line for ``hil run``, refreshed at most 4 times a second.

    Refreshing happens in the loop's thread right after a command was sent
    (``auto_refresh=False``), so no rendering thread competes with the loop.
    """

    def __init__(self, console: Console, opts: Any) -> None:
        self._console = console
        self._opts = opts
        self._live = Live(console=console, auto_refresh=False, transient=True)
        self._last = 0.0

    def start(self) -> None:
        """Show the display."""
        self._live.start()

    def stop(self) -> None:
        """Remove the display."""
        self._live.stop()

    def update(self, st: LoopStatus) -> None:
        """Loop callback: redraw when 0.25 s have passed since the last redraw."""
        now = time.monotonic()
        if now - self._last < 0.25:
            return
        self._last = now
        table = Table(show_header=True, header_style="bold", box=None)
        for col in (
            "t [s]",
            "k",
            "x [m]",
            *[f"θ{i + 1} [rad]" for i in range(len(st.y) - 1)],
            "u [m/s²]",
            "late [µs]",
            "missed",
        ):
            table.add_column(col, justify="right")
        table.add_row(
            f"{st.t_s:7.2f}",
            str(st.k),
            f"{st.y[0]:+.4f}",
            *[f"{v:+.4f}" for v in st.y[1:]],
            f"{st.u:+.3f}",
            f"{st.late_us:6.0f}",
            str(st.missed),
        )
        self._live.update(table, refresh=True)


def _fmt(v: float, spec: str) -> str:
    return "n/a" if v is None or (isinstance(v, float) and math.isnan(v)) else format(v, spec)


def print_summary(console: Console, result: Any) -> None:
    """The end-of-run table: max |x|, final x, RMS θ, events, lateness, missed deadlines."""
    s = result.summary
    table = Table(title="hil run summary", show_header=False)
    table.add_column("figure")
    table.add_column("value", justify="right")
    table.add_row("backend", result.backend)
    table.add_row("cycles", f"{s.cycles} ({s.duration_s:.2f} s)")
    table.add_row("max |x|", f"{_fmt(s.max_abs_x_m, '.4f')} m")
    table.add_row("final x", f"{_fmt(s.final_x_m, '+.4f')} m")
    for i, v in enumerate(s.rms_theta_rad):
        table.add_row(f"RMS θ{i + 1}", f"{_fmt(v, '.5f')} rad")
    trips = [e for e in s.events if e["kind"] not in NON_TRIP_EVENTS]
    table.add_row("events", str(len(trips)) + (f" ({trips[0]['kind']})" if trips else ""))
    table.add_row("lateness p99 / max", f"{s.late_p99_us:.0f} / {s.late_max_us:.0f} µs")
    table.add_row("missed deadlines", str(s.missed_deadlines))
    table.add_row("missed feedback (held)", str(s.missed_feedback))
    if s.bus_errors:
        table.add_row("bus errors", str(s.bus_errors))
    table.add_row("compute median / p99", f"{s.compute_median_us:.1f} / {s.compute_p99_us:.1f} µs")
    table.add_row("saturated cycles", str(s.saturated_cycles))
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
