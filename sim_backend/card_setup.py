"""What every simulated card's firmware (Python or C) builds from its arguments.

:func:`card_setup` checks the constructor arguments that
:class:`sim_backend.firmware_core.FirmwareCore` and
:class:`sim_backend.c_firmware.CFirmware` share and builds the plant at its initial state,
the noise generator and the fault injector, so the two firmwares cannot drift apart in
how a card starts.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING, Any, Generic, TypeVar

from sim_backend.card_types import (
    InitialState,
    check_node_id,
    check_u8_tuple,
    check_watchdog_ms,
    split_initial_state,
)
from sim_backend.plant_state import PlantState

if TYPE_CHECKING:
    import numpy as np

    from sim_backend.fault_plan import Fault, FaultPlan
    from sim_backend.faults import FaultInjector
    from sim_backend.operator import Hands, ScriptedOperator
    from sim_backend.params import SimParams

__all__ = ["CardSetup", "LazyGenerator", "card_setup", "operator_hands"]


class LazyGenerator:
    """``numpy.random.default_rng(seed)``, made at its first use: the same numbers (the
    generator is the one it would have been, drawn from in the same order), and a card
    whose encoders have no noise (the rigs' default) never imports numpy (issue #24)."""

    def __init__(self, seed: int) -> None:
        self._seed = seed
        self._gen: np.random.Generator | None = None

    @property
    def generator(self) -> np.random.Generator:
        """The numpy Generator itself."""
        if self._gen is None:
            import numpy as np

            self._gen = np.random.default_rng(self._seed)
        return self._gen

    def standard_normal(self, *args: Any, **kwargs: Any) -> Any:
        """``Generator.standard_normal``."""
        return self.generator.standard_normal(*args, **kwargs)

    def __getattr__(self, name: str) -> Any:
        # everything else of the Generator's (``_`` names are this object's own)
        if name.startswith("_"):
            raise AttributeError(name)
        return getattr(self.generator, name)


#: The plant a card is set up with: :class:`sim_backend.physics.CartPendulum` for the
#: Python cards, a :class:`PlantState` for the compiled sim (its plant integrates in C).
P = TypeVar("P", bound=PlantState)


class CardSetup(Generic[P]):
    """The checked identity, the plant and the randomness of a card (what
    :func:`card_setup` gives back; a plain class: a NamedTuple costs ~1 M instructions to
    make, in the first run of every process, and nothing unpacks this one)."""

    __slots__ = (
        "boot_counter",
        "fault_injector",
        "fw_version",
        "node_id",
        "physics",
        "protocol_version",
        "rng",
        "watchdog_ms",
    )

    def __init__(
        self,
        node_id: int,
        protocol_version: tuple[int, ...],
        fw_version: tuple[int, ...],
        boot_counter: int,
        watchdog_ms: int,
        physics: P,
        rng: LazyGenerator,
        fault_injector: FaultInjector | None,
    ) -> None:
        self.node_id = node_id
        self.protocol_version = protocol_version
        self.fw_version = fw_version
        self.boot_counter = boot_counter
        self.watchdog_ms = watchdog_ms
        self.physics = physics
        self.rng = rng
        self.fault_injector = fault_injector


def card_setup(
    params: SimParams,
    *,
    plant: type[P],
    node_id: int | None,
    protocol_version: tuple[int, int],
    fw_version: tuple[int, int, int],
    boot_counter: int,
    watchdog_timeout_ms: int,
    initial_state: InitialState | None,
    initial_angle_rad: float | None,
    seed: int,
    faults: FaultPlan | Sequence[str | Fault] | None,
) -> CardSetup[P]:
    """Check a card's arguments and build its plant, a ``plant`` (at the initial state),
    its seeded noise generator and its fault injector (None without faults).

    Raises:
        ValueError: a bad node id, version, boot counter, watchdog timeout, initial state
            (or both ``initial_state`` and ``initial_angle_rad``), or fault.
    """
    node = check_node_id(params.node_id if node_id is None else node_id)
    proto = check_u8_tuple("protocol_version", protocol_version, 2)
    fw = check_u8_tuple("fw_version", fw_version, 3)
    (boot,) = check_u8_tuple("boot_counter", (boot_counter,), 1)
    wd_ms = check_watchdog_ms(watchdog_timeout_ms)
    phys = plant.from_params(params)
    if initial_state is not None and initial_angle_rad is not None:
        raise ValueError("give initial_state or initial_angle_rad, not both")
    if initial_state is None:
        initial_state = 0.0 if initial_angle_rad is None else float(initial_angle_rad)
    x, xd, ths, thds = split_initial_state(initial_state, phys.n_links)
    phys.set_state(x, xd, ths, thds)
    injector = _injector(faults, seed=seed, node_id=node, period_s=params.period_s)
    return CardSetup(node, proto, fw, boot, wd_ms, phys, LazyGenerator(seed), injector)


def _injector(
    faults: FaultPlan | Sequence[str | Fault] | None, *, seed: int, node_id: int, period_s: float
) -> FaultInjector | None:
    """The fault injector of ``faults`` (None without faults).

    Raises:
        ValueError: a bad fault.
    """
    if faults is None or (isinstance(faults, list | tuple) and not faults):
        return None  # no fault planned (a run's usual case): the fault modules not imported
    from sim_backend.fault_plan import as_plan
    from sim_backend.faults import FaultInjector

    plan = as_plan(faults)
    return FaultInjector(plan, seed=seed, node_id=node_id, period_s=period_s) if plan else None


def operator_hands(
    operator: ScriptedOperator | None,
    params: SimParams,
    note: Callable[[str, str], None],
) -> Hands | None:
    """The hands of a scripted ``operator`` on the rig of ``params`` (None without one),
    their actions given to ``note(kind, message)``."""
    if operator is None:
        return None  # no operator (a run's usual case): sim_backend.operator not imported
    from sim_backend.operator import Hands

    return Hands(operator, params.rk4_hz, params.rail.limit_switch_m, note)
