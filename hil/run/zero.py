"""``hil zero``: the pendulum encoders' zero, found with the pendulum hanging at rest.

At power-up an incremental encoder counts from wherever it was, so the count that reads
upright (``zero_count``) changes with every power cycle. With the drive off and the
pendulum hanging at rest, the hanging count is half a turn from upright: ``zero_count`` is
the mean hanging count less ``pi * counts_per_unit``, rounded half up, which makes the
hanging pendulum read pi and upright 0 (``AxisConfig.to_si``). On a tilted track the hanging
rest is pi from the balance point, so this zero is also the one the controller wants.

The drive is never enabled. For ``duration_s`` the encoders are read every period; each
link must be still (its count's spread within ``still_rad``), and the noise (the standard
deviation of the count) is reported.
"""

from __future__ import annotations

import logging
import math
import statistics
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from hil.errors import HilError
from hil.rig.config import RigConfig
from hil.run.procedure import CardSession

__all__ = ["LinkZero", "NotStill", "ZeroResult", "measure_zero"]

log = logging.getLogger(__name__)

#: How far a link may move while it is measured and still count as at rest, rad.
STILL_RAD = 0.01


class NotStill(HilError):
    """The pendulum moved while ``hil zero`` measured it (exit code 1)."""


@dataclass(frozen=True)
class LinkZero:
    """One link's measurement.

    Attributes:
        name: the encoder's name (``theta``, ``theta1`` ...).
        axis: the card axis (1, 2).
        counts_per_unit: counts per radian.
        zero_count_before: the rig file's ``zero_count``.
        mean_count: the mean hanging count.
        std_counts: the count's standard deviation (the noise), counts.
        range_counts: the count's spread (max - min), counts.
        zero_count: the new ``zero_count``: hanging reads pi, upright 0.
    """

    name: str
    axis: int
    counts_per_unit: float
    zero_count_before: int
    mean_count: float
    std_counts: float
    range_counts: int
    zero_count: int

    @property
    def noise_rad(self) -> float:
        """The noise as an angle, rad."""
        return self.std_counts / abs(self.counts_per_unit)

    @property
    def range_rad(self) -> float:
        """The spread as an angle, rad."""
        return self.range_counts / abs(self.counts_per_unit)

    @property
    def reads_before_rad(self) -> float:
        """What the hanging link read with the old zero, rad (wrapped to (-pi, pi])."""
        value = (self.mean_count - self.zero_count_before) / self.counts_per_unit
        wrapped = math.remainder(value, math.tau)
        return math.pi if wrapped <= -math.pi else wrapped

    @property
    def change_counts(self) -> int:
        """How far the zero moved, counts."""
        return self.zero_count - self.zero_count_before


@dataclass(frozen=True)
class ZeroResult:
    """What ``hil zero`` found.

    Attributes:
        rig: the rig as configured.
        links: one per pendulum link.
        samples: feedback sets read.
        duration_s: how long, s.
        still_rad: the stillness limit used, rad.
    """

    rig: RigConfig
    links: tuple[LinkZero, ...]
    samples: int
    duration_s: float
    still_rad: float

    @property
    def zero_counts(self) -> dict[int, int]:
        """``{encoder index: zero_count}`` of the links (for :mod:`hil.rig.rig_edit`)."""
        return {link.axis: link.zero_count for link in self.links}

    def toml_lines(self) -> str:
        """The rig-file lines to change, one ``[[encoders]]`` table each."""
        out = []
        for link in self.links:
            out.append(f"# [[encoders]] #{link.axis} ({link.name}): hanging reads pi, upright 0")
            out.append(f"zero_count = {link.zero_count}")
        return "\n".join(out)


def measure_zero(
    uri: str,
    rig: RigConfig,
    *,
    duration_s: float = 3.0,
    still_rad: float = STILL_RAD,
    lockstep: bool = False,
    seed: int = 0,
    initial_angle_rad: float = math.pi,
    sim_options: Mapping[str, Any] | None = None,
    log_path: Path | None = None,
) -> ZeroResult:
    """Read the hanging pendulum's encoders for ``duration_s`` with the drive off and
    compute each link's ``zero_count`` (module docstring). ``lockstep``, ``seed``,
    ``initial_angle_rad`` and ``sim_options`` are for the simulated rig (``vcan``).

    Raises:
        NotStill: a link moved more than ``still_rad`` (exit 1).
        HilError: the drive is enabled (someone else's run?), the card reports a fault,
            no feedback arrived; NoCard, BackendUnavailable, ConfigError as for a run.
    """
    n_cycles = max(2, round(duration_s / rig.period_s))
    counts: list[list[int]] = [[] for _ in range(rig.n_links)]
    with CardSession(
        uri,
        rig,
        "zero",
        lockstep=lockstep,
        seed=seed,
        initial_angle_rad=initial_angle_rad,
        sim_options=sim_options,
        log_path=log_path,
    ) as session:
        session.safety.set_checks(angle_limit=False)
        session.event("zero", f"reading the hanging pendulum for {duration_s:g} s, drive off")
        for _ in range(n_cycles):
            fb = session.cycle()
            if fb is None:
                continue
            if fb.status[0].enabled:
                raise HilError("the drive is enabled: hil zero needs it off (is a run going on?)")
            session.safety.check_feedback(fb, session.periods_since_last(fb))
            for i in range(rig.n_links):
                counts[i].append(fb.counts[1 + i])
        if not counts[0]:
            raise HilError("no feedback arrived while reading the encoders")
        links = []
        for i, series in enumerate(counts):
            axis = rig.encoders[1 + i]
            mean = statistics.fmean(series)
            spread = max(series) - min(series)
            link = LinkZero(
                name=axis.name,
                axis=1 + i,
                counts_per_unit=axis.counts_per_unit,
                zero_count_before=axis.zero_count,
                mean_count=mean,
                std_counts=statistics.pstdev(series),
                range_counts=spread,
                zero_count=math.floor(mean - math.pi * axis.counts_per_unit + 0.5),
            )
            if link.range_rad > still_rad:
                raise NotStill(
                    f"{axis.name} moved {link.range_rad:.4f} rad ({spread} counts) in "
                    f"{duration_s:g} s (still means within {still_rad} rad): let the "
                    "pendulum hang at rest and run hil zero again"
                )
            links.append(link)
        result = ZeroResult(rig, tuple(links), len(counts[0]), duration_s, still_rad)
        for link in links:
            session.event(
                "zero",
                f"{link.name}: mean {link.mean_count:.1f} counts, noise {link.std_counts:.2f} "
                f"counts, zero_count {link.zero_count_before} -> {link.zero_count}",
            )
    return result
