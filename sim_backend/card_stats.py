"""The counters of a simulated card: :class:`FirmwareStats` (``stats`` of every card).

Its own module, re-exported by :mod:`sim_backend.card_types` (and the package): a run
that never asks a card for its counters, the usual one, does not make the class (a
frozen dataclass costs ~4 M instructions to make; the cards keep their counters in C or
as plain integers and build a snapshot when asked).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

__all__ = ["FirmwareStats"]


@dataclass(frozen=True, slots=True)
class FirmwareStats:
    """Counters of a :class:`CardFirmware` (a snapshot).

    Attributes:
        frames_rx: every frame given to ``handle``.
        malformed: frames for this node that failed to decode (dropped).
        foreign: frames for another node id, or not an 11-bit id (ignored).
        ignored_frames: well-formed card-to-host frames carrying this node id.
        ignored_commands: Commands for an axis without a drive or a disabled drive.
        syncs: Syncs answered.
        commands: Commands received (applied or not).
        faults_latched: faults latched on any axis.
    """

    frames_rx: int = 0
    malformed: int = 0
    foreign: int = 0
    ignored_frames: int = 0
    ignored_commands: int = 0
    syncs: int = 0
    commands: int = 0
    faults_latched: int = 0

    def plus(self, counts: Any) -> FirmwareStats:
        """These counters plus ``counts``' (anything with the same attributes: the C card's
        ``hil_card_stats_t``, :class:`sim_backend.c_bindings.CStats`)."""
        return FirmwareStats(
            frames_rx=self.frames_rx + counts.frames_rx,
            malformed=self.malformed + counts.malformed,
            foreign=self.foreign + counts.foreign,
            ignored_frames=self.ignored_frames + counts.ignored_frames,
            ignored_commands=self.ignored_commands + counts.ignored_commands,
            syncs=self.syncs + counts.syncs,
            commands=self.commands + counts.commands,
            faults_latched=self.faults_latched + counts.faults_latched,
        )
