"""The copy of the compiled sim's plant that :attr:`sim_backend.c_sim.CSim.physics` gives
(for test harnesses and ``hil sim``'s hold): a :class:`sim_backend.physics.CartPendulum`,
so imported only when a copy is asked for (a run's compiled sim integrates in C and never
imports the Python integrator)."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

from sim_backend.physics import CartPendulum

__all__ = ["PlantCopy"]


class PlantCopy(CartPendulum):
    """:attr:`sim_backend.c_sim.CSim.physics`: a copy of the compiled plant whose
    :meth:`set_state` places the compiled plant too."""

    owner: Any = None
    """The :class:`sim_backend.c_sim.CSim` whose plant this copies (None: a copy only)."""

    def set_state(
        self, x: float, xdot: float, thetas: Sequence[float], thetadots: Sequence[float]
    ) -> None:
        """:meth:`CartPendulum.set_state`, on this copy and on the card's plant.

        Raises:
            ValueError: as :meth:`CartPendulum.set_state`.
        """
        super().set_state(x, xdot, thetas, thetadots)
        if self.owner is not None:
            th = [*self._th, 0.0][:2]
            thd = [*self._thd, 0.0][:2]
            lib = self.owner._lib
            lib.hil_sim_set_state(self.owner._sim, self._x, self._xd, th[0], th[1], thd[0], thd[1])
