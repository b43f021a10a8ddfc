"""The rig file's schema: every table, key, type and range, checked in one place.

:func:`hil.rig.validate.validate` walks a parsed rig document (a TOML file, or one after
``--set`` overrides) against :data:`RIG_SCHEMA`: an unknown table or key is an error with a
``difflib`` "did you mean" hint, every value is checked for its type, for finiteness
and for its documented range, and then the keys that constrain each other are
checked together. The value specifications are in :mod:`hil.rig.specs`.
The command-line values that ``hil run`` and ``hil sim`` share (``--duration``,
``--initial-angle``, ``--seed``, ``--eta``, ``--pulse``) have their ranges here too
(:data:`OPTION_SPECS`), so the two commands check them alike.

Why these bounds (docs/rig-file.md has the table, :func:`range_table_markdown`):
they are wide enough for any real rig of this family and narrow enough that the
simulated rig, the LQR design and the card's wire format stay numerically sound.
``u_max_mps2`` stays inside the Command's signed 32-bit setpoint in µm/s²
(±2147.48 m/s²); ``theta_max_rad`` <= pi/2 (past horizontal a pendulum is down,
not balancing); ``rk4_hz`` <= 100 kHz (beyond it a run takes hours per simulated
second); times are at most a day; seeds are numpy's 0..2**32-1.

Errors are :class:`RigFileError` (a :class:`~hil.errors.ConfigError`, exit code 2)
with one line naming the table and the key.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any, Final

from hil.errors import ConfigError
from hil.rig.specs import (
    DAY_S,
    INT32_MAX,
    INT32_MIN,
    MAX_ITEMS,
    RK4_HZ_MAX,
    U_WIRE_MAX_MPS2,
    Array,
    Choice,
    NodeSet,
    Num,
    Spec,
    Table,
    Tables,
    Text,
    _fmt,
)

# --- the schema -------------------------------------------------------------------------

_LINK = Table(
    {
        "mass_kg": Num(0.001, 100.0, "kg", doc="link mass"),
        "length_m": Num(0.01, 10.0, "m", doc="pivot to the next pivot (or the tip)"),
        "com_m": Num(0.001, 10.0, "m", doc="pivot to the centre of mass, <= `length_m`"),
        "inertia_kgm2": Num(0.0, 100.0, "kg m^2", doc="moment of inertia about the COM"),
        "joint_viscous_Nms_per_rad": Num(
            0.0, 100.0, "N m s/rad", default=0.0, doc="viscous friction of the lower joint"
        ),
    }
)


def _plant(required: bool) -> Table:
    return Table(
        {
            "cart_mass_kg": Num(0.01, 100.0, "kg", doc="cart mass M"),
            "cart_viscous_Ns_per_m": Num(
                0.0, 1000.0, "N s/m", default=0.0, doc="viscous cart friction"
            ),
            "cart_coulomb_N": Num(0.0, 1000.0, "N", default=0.0, doc="Coulomb cart friction"),
            "gravity_mps2": Num(0.1, 30.0, "m/s^2", default=9.81, doc="g"),
            "track_tilt_rad": Num(-0.2, 0.2, "rad", default=0.0, doc="track inclination"),
            "links": Tables(_LINK, 1, 2, doc="one table per link (1 single, 2 double)"),
        },
        required=required,
    )


RIG_SCHEMA: Final = Table(
    {
        "rig": Table(
            {
                "name": Text(required=False, doc="rig name (default: the file's stem)"),
                "kind": Choice(("single", "double"), doc="number of links"),
                "period_s": Num(0.0005, 0.1, "s", doc="control period T"),
                "node_id": Num(1, 15, integer=True, default=1, doc="the card's CAN node id"),
            }
        ),
        "plant": _plant(required=True),
        "model": _plant(required=False),
        "servo": Table(
            {
                "bandwidth_hz": Num(0.1, 10000.0, "Hz", doc="acceleration lag corner"),
                "accel_max_mps2": Num(0.01, 1000.0, "m/s^2", doc="setpoint clamp"),
                "vel_max_mps": Num(0.001, 100.0, "m/s", doc="velocity reference clamp"),
                "velocity_gain_Ns_per_m": Num(0.0, 1.0e5, "N s/m", doc="velocity gain K_v"),
                "force_max_N": Num(0.01, 1.0e5, "N", doc="drive force saturation"),
            }
        ),
        "rail": Table(
            {
                "stop_m": Num(0.0, 100.0, "m", lo_open=True, doc="hard end stops"),
                "limit_switch_m": Num(0.0, 100.0, "m", lo_open=True, doc="limit switches"),
                "soft_limit_m": Num(0.0, 100.0, "m", lo_open=True, doc="host soft limit"),
            }
        ),
        "encoders": Tables(
            Table(
                {
                    "name": Text(required=False, doc="signal name (default axis<i>)"),
                    "unit": Choice(("m", "rad"), doc="axis 0 `m`, the others `rad`"),
                    "counts_per_unit": Num(1.0, 1.0e9, "counts/unit", doc="counts per m/rad"),
                    "zero_count": Num(
                        INT32_MIN, INT32_MAX, "counts", integer=True, default=0, doc="zero"
                    ),
                }
            ),
            1,
            4,
            doc="one per output: x and one angle per link",
        ),
        "sim": Table(
            {
                "rk4_hz": Num(
                    1000.0, RK4_HZ_MAX, "Hz", default=1000.0, doc="a whole multiple of 1/period_s"
                ),
                "encoder_noise_counts": Num(
                    0.0, 1.0e6, "counts", default=0.0, doc="encoder noise standard deviation"
                ),
                # the sim wraps its counts to 32 bits, so any offset is sound; +-2**53 keeps
                # it exact as a float (a sweep may draw it from a float distribution)
                "encoder_offset_counts": Array(
                    Num(-(2**53), 2**53, "counts", integer=True),
                    1,
                    4,
                    required=False,
                    length_text="one per `[[encoders]]`",
                    doc="the sim encoders' zero error (counts wrap at 32 bits)",
                ),
            },
            required=False,
        ),
        "lqr": Table(
            {
                "q_diag": Array(
                    Num(0.0, 1.0e9),
                    1,
                    6,
                    length_text="one per state (4 single, 6 double)",
                    doc="diagonal of Q",
                ),
                "r": Num(1.0e-6, 1.0e6, doc="R, (m/s^2)^-2"),
            }
        ),
        "safety": Table(
            {
                "theta_max_rad": Num(
                    0.0,
                    math.pi / 2,
                    "rad",
                    lo_open=True,
                    range_text="(0, pi/2]",
                    doc="fallen beyond |theta|",
                ),
                "u_max_mps2": Num(
                    0.0, U_WIRE_MAX_MPS2, "m/s^2", lo_open=True, doc="command clamp (wire range)"
                ),
                "saturation_trip_s": Num(0.0, 60.0, "s", lo_open=True, doc="saturation trip"),
                # bounded by the card watchdog (a cross-check), not by a range of its own
                "feedback_timeout_periods": Num(
                    1,
                    INT32_MAX,
                    "periods",
                    integer=True,
                    default=2,
                    range_text=">= 1, and times `period_s` < `watchdog_ms`",
                    doc="missing feedback sets in a row that trip",
                ),
                # bounded by the rail and u_max_mps2 (a cross-check), within the wire's range
                "watchdog_ms": Num(
                    10,
                    60_000,
                    "ms",
                    integer=True,
                    default=50,
                    range_text="1/2 `u_max_mps2` t^2 <= `limit_switch_m` - `soft_limit_m`, "
                    "t in [10, 60000]",
                    doc="card watchdog",
                ),
                "stop_ramp_s": Num(0.0, 10.0, "s", default=0.3, doc="controlled stop, at most"),
                "max_step_m": Num(
                    0.0, 1.0, "m", lo_open=True, default=0.02, doc="glitch: cart step a period"
                ),
                "max_step_rad": Num(
                    0.0,
                    math.pi,
                    "rad",
                    lo_open=True,
                    hi_open=True,
                    default=0.2,
                    range_text="(0, pi)",
                    doc="glitch: angle step a period",
                ),
                # loop health (hil.control.loop_health; docs/safety.md "Loop health")
                "late_limit_us": Num(
                    0.0,
                    1.0e6,
                    "us",
                    lo_open=True,
                    default=2500.0,
                    range_text="(0, `period_s`)",
                    doc="a cycle waking later than this is late",
                ),
                "late_cycles_in_a_row": Num(
                    1, 1_000_000, "cycles", integer=True, default=10, doc="late in a row: trip"
                ),
                "late_share_max": Num(
                    0.0, 1.0, lo_open=True, default=0.2, doc="share of late slots: trip"
                ),
                "late_window_s": Num(
                    0.0,
                    60.0,
                    "s",
                    lo_open=True,
                    default=1.0,
                    range_text="[`period_s`, 60] s",
                    doc="window of `late_share_max`",
                ),
                "interval_slack_periods": Num(
                    0.0,
                    1000.0,
                    "periods",
                    lo_open=True,
                    default=0.7,
                    doc="`fixed_period` controller: card interval beyond the cycles",
                ),
            }
        ),
        "pidnnc": Table(
            {
                "nodes": NodeSet(default="PD", doc="active hidden nodes"),
                "eta_mode": Choice(("fixed", "adaptive"), default="fixed", doc="learning rate"),
                "eta": Num(-1.0e6, 1.0e6, default=0.0, doc="fixed learning rate"),
                "eta_max": Num(0.0, 1.0e6, lo_open=True, required=False, doc="adaptive cap"),
                "adaptive_fraction": Num(
                    0.0, 1.0, lo_open=True, default=0.5, doc="of the Theorem-1 bound"
                ),
                "weight_clamp": Num(0.0, 1.0e12, lo_open=True, default=1.0e5, doc="|w| bound"),
                "w_eps": Num(0.0, 1.0, default=1.0e-9, doc="Theorem 1: weights left out"),
                "history_init": Choice(
                    ("first-sample", "paper"),
                    default="first-sample",
                    doc="u(-1), e(-1), w3(-1), y(-1): bumpless, or the paper's zeros",
                ),
                "d_input": Choice(
                    ("auto", "error_difference", "velocity_estimate"),
                    default="auto",
                    doc="what the D node differentiates: eq (3) on the errors, or the "
                    "`[estimator]`'s velocities; `auto`: (3) with the backward difference, "
                    "else the estimate",
                ),
            },
            required=False,
        ),
        "controller": Table(
            {
                "name": Text(
                    required=False,
                    doc="the controller: a name (`hil run --help` lists them), "
                    "`FILE.py:Class` (relative to this file) or `package.module:Class`; "
                    "`--controller` overrides it (docs/controllers.md)",
                ),
                "step_budget_us": Num(
                    1.0,
                    1.0e6,
                    "us",
                    required=False,
                    doc="a step() longer than this is counted as an overrun "
                    "(default: the controller's own, else 20 % of `period_s`)",
                ),
            },
            required=False,
            open_tables=True,
        ),
        "estimator": Table(
            {
                "kind": Choice(
                    ("backward_difference", "filtered_derivative", "observer"),
                    default="backward_difference",
                    doc="the velocity estimate (docs/pidnnc.md)",
                ),
                "history_init": Choice(
                    ("first-sample", "zero"), default="first-sample", doc="y(-1): y(0) or 0"
                ),
                "cutoff_hz": Num(
                    0.0, 1.0e4, "Hz", lo_open=True, required=False, doc="filtered_derivative"
                ),
                "input_noise": Num(
                    0.0, 1.0e4, "m/s^2", default=1.0, doc="observer: cart acceleration error"
                ),
                "accel_noise": Array(
                    Num(0.0, 1.0e4, lo_open=True),
                    1,
                    3,
                    required=False,
                    length_text="one, or one per output",
                    doc="observer: per-DOF process noise (m/s^2, rad/s^2); default 0.1, 1",
                ),
                "measurement_noise": Array(
                    Num(0.0, 1.0, lo_open=True),
                    1,
                    3,
                    required=False,
                    length_text="one, or one per output",
                    doc="observer: per-output noise (m, rad); default the quantisation",
                ),
            },
            required=False,
        ),
        "disturbance": Table(
            {
                "pulse": Tables(
                    Table(
                        {
                            "t_start_s": Num(0.0, DAY_S, "s", doc="start, simulation time"),
                            "width_s": Num(0.0, DAY_S, "s", lo_open=True, doc="duration"),
                            "force_N": Num(-1000.0, 1000.0, "N", doc="horizontal force"),
                            "target": Choice(("cart", "pole"), default="cart", doc="where"),
                        }
                    ),
                    0,
                    MAX_ITEMS,
                    required=False,
                    single_ok=True,
                    doc="force pulses on the simulated rig",
                )
            },
            required=False,
        ),
        "calibration": Table(
            {
                "zeroed_utc": Text(
                    required=False, doc="when `hil zero --write` last ran (ISO 8601, UTC)"
                ),
                "zero_noise_counts": Array(
                    Num(0.0, 1.0e6, "counts"),
                    1,
                    3,
                    required=False,
                    length_text="one per link",
                    doc="the pendulum encoders' noise σ `hil zero` found",
                ),
                "homed_utc": Text(
                    required=False, doc="when `hil home --write` last ran (ISO 8601, UTC)"
                ),
                "travel_m": Num(
                    0.0, 200.0, "m", lo_open=True, required=False, doc="travel `hil home` found"
                ),
                "travel_error_m": Num(
                    -100.0, 100.0, "m", required=False, doc="that less 2 x `limit_switch_m`"
                ),
            },
            required=False,
        ),
        "fault": Tables(
            None,
            0,
            MAX_ITEMS,
            required=False,
            single_ok=True,
            # Their kinds and keys belong to the simulated card (sim_backend.fault_plan):
            # hil.rig.validate checks each table with its parser when the file is read.
            doc="lab faults of the simulated card (docs/fault-policy.md)",
        ),
    }
)
"""The whole rig file. docs/rig-file.md has it as tables (:func:`range_table_markdown`)."""

#: The command-line values ``hil run`` and ``hil sim`` share, by option name.
OPTION_SPECS: Final[Mapping[str, Num]] = {
    "--duration": Num(0.0, DAY_S, "s", lo_open=True, doc="run length"),
    "--initial-angle": Num(
        -math.pi, math.pi, "rad", range_text="[-pi, pi]", doc="initial angle of every link"
    ),
    "--seed": Num(0, 2**32 - 1, integer=True, doc="encoder-noise seed (numpy)"),
    "--eta": Num(-1.0e6, 1.0e6, doc="PIDNNC fixed learning rate, as [pidnnc] eta"),
}


def spec_at(path: Sequence[str]) -> Spec | None:
    """The schema of a dotted path (``["safety", "u_max_mps2"]``), None if unknown."""
    node: Spec | None = RIG_SCHEMA
    for part in path:
        if isinstance(node, Tables):
            node = node.table
        if not isinstance(node, Table) or part not in node.keys:
            return None
        node = node.keys[part]
    return node


def default(table: str, key: str) -> Any:
    """The documented default of ``[table] key`` (None: none, the key is required).

    Raises:
        KeyError: no such key in the schema.
    """
    spec = spec_at([*table.split("."), key])
    if spec is None:
        raise KeyError(f"{table}.{key}")
    return getattr(spec, "default", None)


def check_option(name: str, value: Any) -> Any:
    """Check a command-line value against :data:`OPTION_SPECS`; returns it.

    Raises:
        ConfigError: out of range, not finite, wrong type (one line naming the option).
    """
    problem = OPTION_SPECS[name].problem(value)
    if problem is not None:
        raise ConfigError(f"{name} {problem}")
    return value


# --- documentation ------------------------------------------------------------------------


def range_table_markdown() -> str:
    """Every key of the rig file with its type, range and default, as a markdown table
    (docs/rig-file.md carries it; a test keeps the two equal)."""
    rows = ["| key | type | range | default | meaning |", "|---|---|---|---|---|"]

    def leaf(sub: Spec, label: str) -> None:
        if isinstance(sub, Num):
            kind = sub.kind()
        elif isinstance(sub, Array):
            kind = "array"
        else:
            kind = "string"
        assert not isinstance(sub, Table | Tables)
        dflt = getattr(sub, "default", None)
        if dflt is not None:
            dflt_text = f"`{_fmt(dflt) if isinstance(dflt, int | float) else dflt}`"
        else:
            dflt_text = "required" if sub.required else "none"
        rows.append(f"| `{label}` | {kind} | {sub.bounds()} | {dflt_text} | {sub.doc} |")

    def table(spec: Table, name: str, label: str) -> None:
        for key, sub in spec.keys.items():
            full = f"{name}.{key}" if name else key
            if isinstance(sub, Table):
                table(sub, full, f"[{full}]")
                if sub.open_tables:
                    rows.append(
                        f"| `[{full}.<name>]` | table | the controller's declared settings "
                        "| the controller's | docs/controllers.md |"
                    )
            elif isinstance(sub, Tables):
                if sub.table is None:
                    sim = "checked by the sim"
                    rows.append(f"| `[[{full}]]` | tables | {sim} | none | {sub.doc} |")
                else:
                    table(sub.table, full, f"[[{full}]]")
            else:
                leaf(sub, f"{label} {key}")

    table(RIG_SCHEMA, "", "")
    return "\n".join(rows) + "\n"
