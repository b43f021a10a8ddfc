"""The PID-like neural network controller (PIDNNC) of Cong and Liang.

Implements equations (1)-(4), (7), (8), (13) and Theorem 1 (14)-(16) of the
paper, following the real-time procedure of section V-A. See docs/pidnnc.md for
the mapping, the rules this implementation had to define (sgn of a zero
difference, guards of the adaptive learning rate, initial conditions) and the
scale of the learning rate.

Plain Python floats and tuples are used on purpose: with s <= 3 outputs, numpy's
per-call overhead would dominate the 200 Hz loop's per-cycle budget.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, fields
from typing import Any, Literal, cast

from hil.control.controllers import pidnnc_sums
from hil.control.controllers.base import (
    FAST_OUTPUT,
    ControlOutput,
    Measurement,
    control_output,
    is_ndarray,
    new_object,
)
from hil.errors import ConfigError, SafetyStop

__all__ = [
    "D_INPUTS",
    "NODE_ORDER",
    "SAMPLE_INTERVALS",
    "TUNABLE_FIELDS",
    "DInput",
    "EtaMode",
    "Pidnnc",
    "PidnncConfig",
    "PidnncHistoryInit",
]

log = logging.getLogger(__name__)

EtaMode = Literal["fixed", "adaptive"]
PidnncHistoryInit = Literal["paper", "first-sample"]
DInput = Literal["error_difference", "velocity_estimate"]

#: What the D node differentiates: ``error_difference`` is (3) itself, on the raw errors;
#: ``velocity_estimate`` takes the change of e_j from the loop's state estimate (see
#: :class:`PidnncConfig`).
D_INPUTS: tuple[str, str] = ("error_difference", "velocity_estimate")

#: What the I and D nodes take as the time between two samples (:class:`Pidnnc`).
SAMPLE_INTERVALS: tuple[str, str] = ("card", "period")

#: The fields :meth:`Pidnnc.retune` may change during a run (the learning rate and its mode).
TUNABLE_FIELDS: tuple[str, ...] = ("eta", "eta_mode", "adaptive_fraction", "eta_max")

#: Hidden nodes in index order: i = 1 integral, i = 2 proportional, i = 3 derivative.
NODE_ORDER: tuple[str, str, str] = ("I", "P", "D")

_DEFAULT_NAMES = {2: ("x", "theta"), 3: ("x", "theta1", "theta2")}
_DEFAULT_UNITS = {2: ("m", "rad"), 3: ("m", "rad", "rad")}


def _floats(name: str, values: Iterable[Any]) -> tuple[float, ...]:
    try:
        out = tuple(float(v) for v in values)
    except (TypeError, ValueError) as err:
        raise ConfigError(f"pidnnc: {name} must be a list of numbers: {err}") from err
    if not all(math.isfinite(v) for v in out):
        raise ConfigError(f"pidnnc: {name} must be finite, got {out}")
    return out


def _normalise_nodes(nodes: str | Iterable[str]) -> tuple[str, ...]:
    items = list(nodes) if not isinstance(nodes, str) else list(nodes.upper())
    bad = [n for n in items if n not in NODE_ORDER]
    if bad:
        raise ConfigError(f"pidnnc: unknown hidden node(s) {bad}; use a subset of I, P, D")
    chosen = tuple(n for n in NODE_ORDER if n in items)
    if not chosen:
        raise ConfigError("pidnnc: at least one hidden node (I, P or D) is required")
    return chosen


@dataclass(frozen=True)
class PidnncConfig:
    """Everything that defines a :class:`Pidnnc` (frozen; JSON round-trips).

    Attributes:
        period_s: sampling period T in seconds (recorded; the equations are in
            periods T, ``Measurement.periods`` a sample; T only matters through the
            initial weights and ``d_input = "velocity_estimate"``).
        nodes: active hidden nodes, any non-empty subset of ``I``, ``P``, ``D``
            (``"PD"`` or ``("P", "D")``); always stored as a tuple in I, P, D order.
        w1: initial integral-node weights ``w1j(0)``, length s (None: zeros).
        w2: initial proportional-node weights ``w2j(0)`` (None: zeros).
        w3: initial derivative-node weights ``w3j(0)`` (None: zeros).
            Weights of inactive nodes are ignored and reported as 0.
        eta_mode: ``"fixed"`` (``eta`` every cycle) or ``"adaptive"``
            (``adaptive_fraction`` times the Theorem-1 bound, ``|eta| <= eta_max``).
        eta: the fixed learning rate; any sign, 0 turns learning off.
        adaptive_fraction: fraction of the Theorem-1 bound, in (0, 1]; 0.5 is
            the midpoint, which minimises the predicted ΔV of (28).
        eta_max: cap on ``|eta|`` in adaptive mode (> 0, required there).
        weight_clamp: bound on ``|w_ij|``; a weight update beyond it (or a
            non-finite weight) raises ``SafetyStop("weight_clamp", ...)``.
        w_eps: weights with ``|w| < w_eps`` are left out of Theorem 1's
            reciprocal sums.
        history_init: ``"paper"`` (section V-A step 3: u(-1) = a1(-1) = 0,
            e(-1) = w3(-1) = y(-1) = 0) or ``"first-sample"`` (e(-1) = e(0),
            w3(-1) = w3(0), y(-1) = y(0), u(-1) = u(0): bumpless).
        d_input: what the D node differentiates. ``"error_difference"`` (default):
            (3) exactly, ``a3 = Σ_j w3j(k) e_j(k) - Σ_j w3j(k-1) e_j(k-1)``, on the
            raw errors. ``"velocity_estimate"``: the error's change over the period is
            taken from the loop's state estimate, ``Δê_j = -T v̂_j`` (``v̂_j`` =
            ``x_hat[2j+1]``), and ``a3 = Σ_j w3j(k) Δê_j + Σ_j (w3j(k) - w3j(k-1))
            e_j(k-1)``, which is (3) rewritten with ``e_j(k) - e_j(k-1)`` replaced by
            ``Δê_j``: with a backward difference over one period it equals (3).
        reference: set points r_j in the output units (None: zeros, regulation).
        output_names: names of the s outputs (None: x, theta[, ...]).
        output_units: units of the s outputs (None: m, rad[, ...]).
        name: controller name.

    Raises:
        ConfigError: on any invalid or inconsistent field.
    """

    period_s: float
    nodes: tuple[str, ...] | str = ("P", "D")
    w1: tuple[float, ...] | None = None
    w2: tuple[float, ...] | None = None
    w3: tuple[float, ...] | None = None
    eta_mode: EtaMode = "fixed"
    eta: float = 0.0
    adaptive_fraction: float = 0.5
    eta_max: float | None = None
    weight_clamp: float = 1.0e5
    w_eps: float = 1.0e-9
    history_init: PidnncHistoryInit = "paper"
    d_input: DInput = "error_difference"
    reference: tuple[float, ...] | None = None
    output_names: tuple[str, ...] | None = None
    output_units: tuple[str, ...] | None = None
    name: str = "pidnnc"

    def __post_init__(self) -> None:
        # Normalise in place (frozen): callers may pass lists or "PD"-style strings.
        def put(attr: str, value: object) -> None:
            object.__setattr__(self, attr, value)

        if not (isinstance(self.period_s, int | float) and math.isfinite(self.period_s)):
            raise ConfigError(f"pidnnc: period_s must be a finite number, got {self.period_s!r}")
        if self.period_s <= 0:
            raise ConfigError(f"pidnnc: period_s must be > 0, got {self.period_s}")
        put("period_s", float(self.period_s))
        put("nodes", _normalise_nodes(self.nodes))

        given = {
            n: _floats(n, v)
            for n, v in (("w1", self.w1), ("w2", self.w2), ("w3", self.w3))
            if v is not None
        }
        if not given:
            raise ConfigError("pidnnc: give at least one of w1, w2, w3")
        lengths = {len(v) for v in given.values()}
        if len(lengths) != 1 or 0 in lengths:
            raise ConfigError(f"pidnnc: w1/w2/w3 must have the same length s >= 1, got {lengths}")
        s = lengths.pop()
        for i, n in enumerate(("w1", "w2", "w3")):
            if NODE_ORDER[i] in self.nodes:
                put(n, given.get(n, (0.0,) * s))
            else:
                put(n, (0.0,) * s)

        if self.eta_mode not in ("fixed", "adaptive"):
            raise ConfigError(
                f"pidnnc: eta_mode must be 'fixed' or 'adaptive', got {self.eta_mode!r}"
            )
        put("eta", _floats("eta", [self.eta])[0])
        frac = _floats("adaptive_fraction", [self.adaptive_fraction])[0]
        if not 0.0 < frac <= 1.0:
            raise ConfigError(f"pidnnc: adaptive_fraction must be in (0, 1], got {frac}")
        put("adaptive_fraction", frac)
        if self.eta_max is not None:
            eta_max = _floats("eta_max", [self.eta_max])[0]
            if eta_max <= 0:
                raise ConfigError(f"pidnnc: eta_max must be > 0, got {eta_max}")
            put("eta_max", eta_max)
        elif self.eta_mode == "adaptive":
            raise ConfigError("pidnnc: eta_max (cap on |eta|) is required in adaptive mode")

        clamp = _floats("weight_clamp", [self.weight_clamp])[0]
        if clamp <= 0:
            raise ConfigError(f"pidnnc: weight_clamp must be > 0, got {clamp}")
        put("weight_clamp", clamp)
        w_eps = _floats("w_eps", [self.w_eps])[0]
        if w_eps < 0:
            raise ConfigError(f"pidnnc: w_eps must be >= 0, got {w_eps}")
        put("w_eps", w_eps)
        for i, n in enumerate(("w1", "w2", "w3")):
            for j, w in enumerate(cast(tuple[float, ...], getattr(self, n))):
                if abs(w) > clamp:
                    raise ConfigError(
                        f"pidnnc: initial w{i + 1}{j + 1} = {w} exceeds weight_clamp {clamp}"
                    )
        if self.history_init not in ("paper", "first-sample"):
            raise ConfigError(
                f"pidnnc: history_init must be 'paper' or 'first-sample', got {self.history_init!r}"
            )

        if self.d_input not in D_INPUTS:
            raise ConfigError(
                f"pidnnc: d_input must be one of {', '.join(D_INPUTS)}, got {self.d_input!r}"
            )

        ref = (0.0,) * s if self.reference is None else _floats("reference", self.reference)
        if len(ref) != s:
            raise ConfigError(f"pidnnc: reference must have {s} entries, got {len(ref)}")
        put("reference", ref)
        names = self.output_names
        names = _DEFAULT_NAMES.get(s, tuple(f"y{j}" for j in range(s))) if names is None else names
        units = self.output_units
        units = _DEFAULT_UNITS.get(s, ("",) * s) if units is None else units
        if len(names) != s or len(units) != s:
            raise ConfigError(f"pidnnc: output_names and output_units must have {s} entries")
        put("output_names", tuple(str(v) for v in names))
        put("output_units", tuple(str(v) for v in units))

    @property
    def n_outputs(self) -> int:
        """Number of inputs s (measured outputs)."""
        return len(cast(tuple[float, ...], self.w2))

    def weights0(self) -> tuple[tuple[float, ...], tuple[float, ...], tuple[float, ...]]:
        """Initial weights ``(w1, w2, w3)`` with inactive nodes' rows zero."""
        return (
            cast(tuple[float, ...], self.w1),
            cast(tuple[float, ...], self.w2),
            cast(tuple[float, ...], self.w3),
        )

    def to_dict(self) -> dict[str, Any]:
        """JSON-serialisable form (tuples as lists); :meth:`from_dict` inverts it."""
        out: dict[str, Any] = {}
        for f in fields(self):
            v = getattr(self, f.name)
            out[f.name] = list(v) if isinstance(v, tuple) else v
        return out

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> PidnncConfig:
        """Build from a mapping (e.g. :meth:`to_dict` output or a TOML table).

        Raises:
            ConfigError: on unknown keys, a missing ``period_s`` or invalid values.
        """
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(d) - known - {"type"})
        if unknown:
            raise ConfigError(f"pidnnc: unknown keys {unknown}")
        if "period_s" not in d:
            raise ConfigError("pidnnc: period_s is required")
        kw: dict[str, Any] = {}
        for k, v in d.items():
            if k == "type":
                continue
            kw[k] = tuple(v) if isinstance(v, list) else v
        return cls(**kw)


class Pidnnc:
    """PIDNNC as a pure controller: deterministic, no I/O, :meth:`reset` restores it.

    ``step`` uses ``meas.y``, ``meas.periods`` (the card's interval since the previous
    sample: the I node integrates over it, the D node differentiates over it; the
    learning rule (13) stays per sample), and ``meas.x_hat``'s velocities only with
    ``d_input = "velocity_estimate"`` (else the D node differentiates the errors
    itself). Internals per cycle, for ``/controller`` (whose record they are, beginning
    with the measurement's ``k`` and ``t``: :attr:`internals_logged`):
    ``e``, ``a`` (a1, a2, a3), ``w`` (3 x s, the weights used at k), ``w_next``,
    ``eta``, ``eta_uncapped`` (the η the rule asked for: adaptive, fraction x bound
    before the cap; fixed, ``eta``), ``eta_capped`` (true when the adaptive cap
    ``eta_max`` bound η), ``eta_bound`` ([lo, hi]; absent when undefined), ``eta_bound_defined``,
    ``eta_branch`` ("14" or "15"; absent with the bound), ``eta_in_bound``, ``p``, ``q``, ``S``,
    ``D``, ``sgn``, ``dV_pred`` (ΔV predicted by (28) for the η used).

    Args:
        config: the frozen configuration.
        sample_interval: ``"card"`` (what every run uses): the I and D nodes use
            ``meas.periods``; ``"period"``: they assume one T a sample, as the PIDNNC did
            before it was given the interval; a log whose description has no
            ``sample_interval`` is replayed so (:meth:`from_describe`), and such a
            controller declares :attr:`fixed_period`.

    Raises:
        ConfigError: ``sample_interval`` is neither.
    """

    #: The step takes ``meas.y`` and ``meas.x_hat`` as lists of floats (it computes on
    #: Python floats anyway): the loop then hands them over so, without numpy.
    takes_floats = True
    #: The internals begin with the measurement's ``k`` and ``t``: the loop writes them as
    #: ``/controller``'s record itself (a new dict each step, kept by nobody else), not a
    #: copy with the cycle's k and t put in front (hil.control.loop).
    internals_logged = True

    def __init__(self, config: PidnncConfig, *, sample_interval: str = "card") -> None:
        #: False (the loop's, when nothing logs /controller: base.Controller): a step's
        #: internals are only what the loop reads, the command the same
        self.log_internals = True
        if sample_interval not in SAMPLE_INTERVALS:
            raise ConfigError(
                f"pidnnc: sample_interval must be one of {', '.join(SAMPLE_INTERVALS)}, "
                f"got {sample_interval!r}"
            )
        self.sample_interval = sample_interval
        self._card_interval = sample_interval == "card"
        self.config = config
        self.name = config.name
        s = config.n_outputs
        self._s = s
        self._range = range(s)
        self._zeros: tuple[float, ...] = (0.0,) * s
        self._r = cast(tuple[float, ...], config.reference)
        self._use = tuple(n in config.nodes for n in NODE_ORDER)
        self._active_rows = tuple(i for i in range(3) if self._use[i])
        self._first_sample = config.history_init == "first-sample"
        self._adaptive = config.eta_mode == "adaptive"
        self._d_estimate = config.d_input == "velocity_estimate"
        # The configuration's numbers, read once per cycle (the config is frozen).
        self._period_s = config.period_s
        self._eta = config.eta
        self._fraction = config.adaptive_fraction
        self._eta_max = cast(float, config.eta_max) if config.eta_max is not None else 0.0
        self._w_eps = config.w_eps
        self._clamp = config.weight_clamp
        # The sums over the outputs written out where they can be (pidnnc_sums).
        self._sums = pidnnc_sums.sums
        self._update = pidnnc_sums.update
        if self._use[1] and self._use[2] and not self._d_estimate and s in (2, 3):
            self._sums = pidnnc_sums.sums2 if s == 2 else pidnnc_sums.sums3
        if s in (2, 3):
            self._update = pidnnc_sums.update2 if s == 2 else pidnnc_sums.update3
        self.reset()

    def retune(self, config: PidnncConfig) -> None:
        """Use ``config``'s :data:`TUNABLE_FIELDS` from the next step on, weights and history
        kept (live tuning, between two cycles: :mod:`hil.control.tuning`).

        Raises:
            ConfigError: ``config`` differs from the current one in another field.
        """
        now = self.config
        other = [f.name for f in fields(config) if getattr(config, f.name) != getattr(now, f.name)]
        if set(other) - set(TUNABLE_FIELDS):
            raise ConfigError(f"pidnnc: only {', '.join(TUNABLE_FIELDS)} can change, not {other}")
        self.config = config
        self._adaptive = config.eta_mode == "adaptive"
        self._eta = config.eta
        self._fraction = config.adaptive_fraction
        self._eta_max = cast(float, config.eta_max) if config.eta_max is not None else 0.0

    # -- state ---------------------------------------------------------------

    def reset(self) -> None:
        """Initial weights, empty history (section V-A step 3 or first-sample)."""
        # The rows are lists, each made once and never changed after (a step makes new
        # ones): /controller's internals hand them out as they are, without a copy.
        self._w: tuple[list[float], ...] = tuple(list(row) for row in self.config.weights0())
        self._primed = False
        self._a1_prev = 0.0
        self._u_prev = 0.0
        self._e_prev: Sequence[float] = self._zeros
        self._y_prev: Sequence[float] = self._zeros
        self._w3_prev: Sequence[float] = self._zeros
        self._k = 0

    @property
    def weights(self) -> tuple[tuple[float, ...], ...]:
        """The weights ``w(k)`` the next step will use, ``(w1, w2, w3)`` each length s."""
        return tuple(tuple(row) for row in self._w)

    @property
    def cycles(self) -> int:
        """Number of completed steps since the last reset."""
        return self._k

    # -- the algorithm (section V-A step 5) ----------------------------------

    def step(self, meas: Measurement) -> ControlOutput:
        """One cycle: errors, hidden outputs, u(k), learning rate, weight update.

        Every sum adds its terms in the order j = 0, 1, ... (and i = 1, 2, 3) from a
        0.0 start, so the results are the same floats whatever the loop's shape (the
        sums over the outputs are :mod:`hil.control.controllers.pidnnc_sums`': loops, or
        written out for s = 2 and 3).
        Across an interval of ``meas.periods`` T (by the card's clock) eq (1) adds
        ``net1 * periods`` and eq (3) is ``(net3(k) - net3(k-1)) / periods``; with
        ``periods == 1`` both are the paper's, bit for bit.

        Returns:
            ``u(k)`` in m/s^2 and the internals listed in the class docstring.

        Raises:
            ValueError: if ``meas.y`` does not have s entries (or ``meas.x_hat`` 2 s,
                with ``d_input = "velocity_estimate"``).
            SafetyStop: ``kind="weight_clamp"`` if an updated weight would exceed
                ``weight_clamp`` or is not finite; the state is then left as it
                was before this call.
        """
        yv = meas.y
        # A list is the loop's (a new one each cycle, of floats): used as it is, and kept
        # as y(k-1) (base.Measurement: a caller does not change it after the step). An
        # array or any other sequence is turned into one.
        y: list[float]
        if yv.__class__ is list:
            y = yv
        else:
            y = yv.tolist() if is_ndarray(yv) else [float(v) for v in yv]
        if len(y) != self._s:
            raise ValueError(f"pidnnc: y has {len(y)} entries, expected {self._s}")
        # The card's interval since the previous sample, in periods T (1 on time): (1)
        # integrates over it and (3) differentiates over it, so that w1 and w3 = k_v / T
        # keep their meaning across a late or skipped sample. x * 1 and x / 1 are exact:
        # on time, the arithmetic is the paper's to the bit.
        periods = meas.periods if self._card_interval else 1
        # (8), (1)-(4) with (7), (22), |e|^2 and Theorem 1's S and D (pidnnc_sums).
        e, a1, a2, a3, u, sgn, p, e2, big_s, big_d = self._sums(self, y, periods, meas.x_hat)
        q = p * e2  # (16)/(25)
        dq = big_d * q
        bound: list[float] | None = None
        branch: str | None = None
        b = 0.0
        if dq != 0.0:
            b = -2.0 * big_s / dq
            if math.isfinite(b):
                # Sign test rather than S*q < 0, which can underflow to 0.
                if big_s != 0.0 and (big_s < 0.0) != (q < 0.0):
                    branch = "14"
                    bound = [0.0, b]
                else:
                    branch = "15"
                    bound = [b, 0.0]

        capped = False
        if self._adaptive:
            if bound is None:
                eta = eta_uncapped = 0.0  # no certificate (and Δw = 0 anyway when q = 0)
            else:
                eta = eta_uncapped = self._fraction * b + 0.0  # -0.0 -> 0.0
                cap = self._eta_max
                if eta > cap:
                    eta, capped = cap, True
                elif eta < -cap:
                    eta, capped = -cap, True
        else:
            eta = eta_uncapped = self._eta

        if branch == "14":
            in_bound = 0.0 < eta <= b
        elif branch == "15":
            in_bound = b <= eta <= 0.0
        else:
            # Dq = 0 ⇒ q = 0 or D = 0 (then S = 0): (28) predicts ΔV = 0 for every η.
            in_bound = True
        dv_pred = big_s * q * eta + 0.5 * big_d * q * q * eta * eta  # (28)

        # (13) with η_ij = η: Δw_ij = η p e_j, the same for every active node i.
        w = self._w
        w_next = self._update(self, e, eta * p)
        if isinstance(w_next, tuple):  # a weight beyond the clamp: nothing committed
            i, j = w_next
            w_bad = w[i][j] + eta * p * e[j]
            raise SafetyStop(
                "weight_clamp",
                f"w{i + 1}{j + 1} would become {w_bad!r} at cycle {self._k} "
                f"(|w| bound {self._clamp}, was {w[i][j]!r}, eta {eta!r}, p {p!r})",
            )

        internals: dict[str, Any]
        if not self.log_internals:  # only what the loop reads (~5 k instructions a cycle)
            internals = {"eta_bound_defined": bound is not None, "eta_capped": capped}
        else:
            internals = {
                "k": meas.k,
                "t": meas.t_s,
                "e": e,
                "a": [a1, a2, a3],
                "w": list(w),
                "w_next": w_next,
                "eta": eta,
                "eta_uncapped": eta_uncapped,
                "eta_capped": capped,
                "eta_bound_defined": bound is not None,
                "eta_in_bound": in_bound,
                "p": p,
                "q": q,
                "S": big_s,
                "D": big_d,
            }
            # (after the display: CPython 3.11 builds one of more than 15 items an item
            # at a time, with its resizes, instead of at once; the same keys, same order)
            internals["sgn"] = sgn
            internals["dV_pred"] = dv_pred
            if bound is not None:  # absent when undefined, as in the log (no nulls there)
                internals["eta_bound"] = bound
                internals["eta_branch"] = branch

        self._a1_prev = a1
        self._u_prev = u
        self._e_prev = e
        self._y_prev = y
        self._w3_prev = w[2]
        self._w = (w_next[0], w_next[1], w_next[2])
        self._primed = True
        self._k += 1
        if not FAST_OUTPUT:
            return control_output(u, internals)
        out = new_object(ControlOutput)  # control_output() written out (once a cycle)
        d = out.__dict__
        d["u"] = u
        d["internals"] = internals
        return out

    @property
    def fixed_period(self) -> bool:
        """Whether its equations assume one T a sample (``sample_interval = "period"``:
        docs/controllers.md, the loop then trips across a skipped slot)."""
        return not self._card_interval

    def describe(self) -> dict[str, Any]:
        """The full configuration (JSON-serialisable), enough to rebuild it for replay."""
        out: dict[str, Any] = {"type": "pidnnc", "sample_interval": self.sample_interval}
        out.update(self.config.to_dict())
        return out

    @classmethod
    def from_describe(cls, d: Mapping[str, Any]) -> Pidnnc:
        """Rebuild from :meth:`describe` output. A description without
        ``sample_interval`` was logged before the PIDNNC used the card's interval: it is
        rebuilt as it ran then (``"period"``), so that its log still verifies.

        Raises:
            ConfigError: if ``d`` is not a valid PIDNNC description.
        """
        if d.get("type", "pidnnc") != "pidnnc":
            raise ConfigError(f"not a PIDNNC description: type {d.get('type')!r}")
        rest = dict(d)
        interval = rest.pop("sample_interval", "period")
        return cls(PidnncConfig.from_dict(rest), sample_interval=interval)
