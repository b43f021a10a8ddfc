"""Where the paper reproduction is: :class:`RunProgress`, passed to the ``progress`` callback
of :func:`hil.campaigns.experiments.run_paper_experiments` after each run."""

from __future__ import annotations

from dataclasses import dataclass

__all__ = ["RunProgress"]


@dataclass(frozen=True)
class RunProgress:
    """Where the reproduction is, after a finished run.

    Attributes:
        done: runs finished so far.
        expected: how many the whole reproduction makes
            (:attr:`ExperimentSettings.expected_runs`; the last runs depend on earlier
            results, so this is the count of the committed pages' settings).
        scenario: the finished run's name (its MCAP file's stem).
        elapsed_s: wall time since the reproduction started, s.
        summary: the run's offset, largest excursion and first safety event, one line.
    """

    done: int
    expected: int
    scenario: str
    elapsed_s: float
    summary: str

    @property
    def left_s(self) -> float | None:
        """The time left at the mean pace so far, s (None before the first run)."""
        if self.done <= 0:
            return None
        return max(0, self.expected - self.done) * self.elapsed_s / self.done

    def __str__(self) -> str:
        left = self.left_s
        eta = "" if left is None else f", ~{left:.0f} s left"
        return (
            f"run {self.done} of {self.expected} ({self.elapsed_s:.0f} s{eta}) "
            f"{self.scenario}: {self.summary}"
        )
