"""The garbage collector of ``hil run``: paused while the run starts, what the start-up
made frozen before the first cycle.

A run's start-up (the imports, the rig, the controller, the sim, the log) makes some
45 000 objects that live as long as the run, and the collector, which counts
allocations, scans them again and again while they are made (a 1-cycle lockstep run:
64 young and 6 middle collections, none in the loop, which frees what it makes), and
once more in the collections of the interpreter's exit. With the collector paused until
the run is set up and the start-up's objects then frozen (``gc.freeze()``: never scanned
again; the collector on again for everything made later), a 1-cycle ``hil run
--lockstep`` executes ~6 % fewer instructions. The cycles' garbage is collected as
before; what stays uncollected is the start-up's own cyclic garbage (~460 objects).

Only for the ``hil`` command as its own process (:data:`OWN_PROCESS` as the click
context's ``obj``, :func:`hil.cli.app.main`): in a process that runs many commands
(tests, tools) the frozen objects are unfrozen when the command ends, so that they are
collected as before.
"""

from __future__ import annotations

import gc
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import Final

__all__ = ["OWN_PROCESS", "start_up_collector"]

#: The click context's ``obj`` when the ``hil`` command is its process's.
OWN_PROCESS: Final = "hil: own process"


@contextmanager
def start_up_collector(own_process: bool) -> Iterator[Callable[[], None]]:
    """Pause the collector for the block; the callable it yields ends the start-up:
    the objects made so far frozen, the collector on again (as it was). Leaving the
    block ends the start-up if nothing did; without ``own_process`` it also unfreezes."""
    was_enabled = gc.isenabled()
    gc.disable()
    started = False

    def end_start_up() -> None:
        nonlocal started
        if started:
            return
        started = True
        gc.freeze()
        if was_enabled:
            gc.enable()

    try:
        yield end_start_up
    finally:
        end_start_up()
        if not own_process:
            gc.unfreeze()
