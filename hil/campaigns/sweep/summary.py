"""What a campaign found: stable fractions per parameter bin and the stability map.

Holds :func:`stability_summary` (overall and per bin of every parameter: one bin per
value of grid and choice parameters, equal-width bins of the others),
:func:`stop_kind_counts` (how the runs ended) and :func:`plot_stability_map` (a PNG heat
map of the stable fraction over two parameters; needs matplotlib).
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from hil.campaigns.sweep.campaign import Campaign
from hil.campaigns.sweep.results import require
from hil.campaigns.sweep.sampling import ParameterSpec
from hil.errors import ConfigError

__all__ = ["BinSummary", "plot_stability_map", "stability_summary", "stop_kind_counts"]


@dataclass(frozen=True)
class BinSummary:
    """Stable fraction of the runs in one bin of one parameter.

    Attributes:
        parameter: parameter name ("" for the whole campaign).
        label: the value (discrete parameters) or ``[lo, hi)`` range.
        runs: runs in the bin.
        stable: stable runs in the bin.
    """

    parameter: str
    label: str
    runs: int
    stable: int

    @property
    def fraction(self) -> float:
        """Stable fraction (NaN for an empty bin)."""
        return self.stable / self.runs if self.runs else math.nan


def _fmt(v: Any) -> str:
    if isinstance(v, float):
        return f"{v:.4g}"
    return str(v)


def _bin_edges(values: np.ndarray, n_bins: int, log_scale: bool) -> np.ndarray:
    lo, hi = float(values.min()), float(values.max())
    if log_scale and lo > 0:
        return np.geomspace(lo, hi if hi > lo else lo * 1.0001, n_bins + 1)
    return np.linspace(lo, hi if hi > lo else lo + 1e-12, n_bins + 1)


def _bins(spec: ParameterSpec, column: list[Any], n_bins: int) -> tuple[list[str], list[int]]:
    """(bin labels, bin index of every row)."""
    if spec.discrete:
        levels = list(spec.values)
        index = {v: i for i, v in enumerate(levels)}
        return [_fmt(v) for v in levels], [index[v] for v in column]
    values = np.asarray(column, dtype=np.float64)
    edges = _bin_edges(values, n_bins, spec.log_scale)
    idx = np.clip(np.searchsorted(edges, values, side="right") - 1, 0, n_bins - 1)
    labels = [
        f"[{_fmt(float(edges[i]))}, {_fmt(float(edges[i + 1]))}{']' if i == n_bins - 1 else ')'}"
        for i in range(n_bins)
    ]
    return labels, [int(i) for i in idx]


def stability_summary(campaign: Campaign, table: Any, n_bins: int = 5) -> list[BinSummary]:
    """Stable fraction overall (first row, ``parameter=""``) and per bin of every parameter.

    Grid and choice parameters get one bin per value; continuous ones ``n_bins``
    equal-width bins (log-width for loguniform) between the smallest and largest value.
    """
    stable = [bool(v) for v in table.column("stable").to_pylist()]
    out = [BinSummary("", "all runs", len(stable), sum(stable))]
    if not stable:
        return out
    for spec in campaign.parameters:
        labels, idx = _bins(spec, table.column(spec.column).to_pylist(), n_bins)
        runs = [0] * len(labels)
        ok = [0] * len(labels)
        for i, s in zip(idx, stable, strict=True):
            runs[i] += 1
            ok[i] += int(s)
        out += [
            BinSummary(spec.name, lab, n, k) for lab, n, k in zip(labels, runs, ok, strict=True)
        ]
    return out


def stop_kind_counts(table: Any) -> dict[str, int]:
    """How many runs ended each way (``"completed"`` for no trip), most frequent first."""
    counts: dict[str, int] = {}
    for v in table.column("stop_kind").to_pylist():
        key = v or "completed"
        counts[key] = counts.get(key, 0) + 1
    return dict(sorted(counts.items(), key=lambda kv: (-kv[1], kv[0])))


def plot_stability_map(
    campaign: Campaign,
    table: Any,
    path: str | os.PathLike[str],
    *,
    x: str | None = None,
    y: str | None = None,
    n_bins: int = 8,
) -> Path:
    """Write a PNG heat map of the stable fraction over two parameters.

    Axes default to ``[plot]`` x/y, else the first two parameters. Grid and choice
    parameters get one cell per value; continuous ones ``n_bins`` bins.

    Raises:
        ConfigError: fewer than two parameters, or an unknown axis.
        HilError: matplotlib is not installed.
    """
    require("matplotlib", "--plot")
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    specs = {p.name: p for p in campaign.parameters}
    xs = x or campaign.plot_x or (campaign.parameters[0].name if campaign.parameters else None)
    ys = y or campaign.plot_y
    if ys is None:
        ys = next((p.name for p in campaign.parameters if p.name != xs), None)
    if xs not in specs or ys not in specs or xs == ys:
        raise ConfigError("a stability map needs two different parameters of the campaign")
    stable = np.asarray([bool(v) for v in table.column("stable").to_pylist()])
    xl, xi = _bins(specs[xs], table.column(specs[xs].column).to_pylist(), n_bins)
    yl, yi = _bins(specs[ys], table.column(specs[ys].column).to_pylist(), n_bins)
    runs = np.zeros((len(yl), len(xl)), dtype=np.int64)
    ok = np.zeros_like(runs)
    for i, j, s in zip(yi, xi, stable, strict=True):
        runs[i, j] += 1
        ok[i, j] += int(s)
    with np.errstate(invalid="ignore", divide="ignore"):
        frac = np.where(runs > 0, ok / np.maximum(runs, 1), np.nan)

    fig = Figure(figsize=(max(4.5, 1.8 + 0.8 * len(xl)), max(3.5, 1.4 + 0.5 * len(yl))), dpi=110)
    FigureCanvasAgg(fig)
    ax = fig.add_subplot()
    image = ax.imshow(
        np.ma.masked_invalid(frac), origin="lower", cmap="RdYlGn", vmin=0, vmax=1, aspect="auto"
    )
    for i in range(len(yl)):
        for j in range(len(xl)):
            if runs[i, j]:
                ax.text(j, i, f"{ok[i, j]}/{runs[i, j]}", ha="center", va="center", fontsize=7)
    ax.set_xticks(range(len(xl)), xl, rotation=45, ha="right", fontsize=8)
    ax.set_yticks(range(len(yl)), yl, fontsize=8)
    ax.set_xlabel(xs)
    ax.set_ylabel(ys)
    ax.set_title(f"{campaign.name}: stable fraction ({len(stable)} runs)", fontsize=10)
    fig.colorbar(image, ax=ax, label="stable fraction")
    fig.tight_layout()
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, metadata={"Software": None})
    return out
