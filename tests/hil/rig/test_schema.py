"""The rig file's schema (issue #9 items 3, 5, 6, 7): unknown names, types, ranges,
the feedback-timeout bound, model mismatch by ``--set``, the bumpless default."""

from __future__ import annotations

import math
import tomllib
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from hil.control.controllers.base import Measurement
from hil.control.controllers.pidnnc import Pidnnc
from hil.control.design import build_controller, gains_for, lqr_design
from hil.errors import ConfigError
from hil.rig.backends import sim_params
from hil.rig.config import load_rig, parse_assignment, parse_rig, with_assignments
from hil.rig.schema import RIG_SCHEMA, range_table_markdown
from tests.hil.rig_fixtures import MINIMAL_SINGLE

PRESET_DIR = Path(__file__).resolve().parents[3] / "hil" / "rig" / "rigs"
DOCS = Path(__file__).resolve().parents[3] / "docs" / "rig-file.md"


def _file_error(tmp_path: Path, text: str) -> str:
    path = tmp_path / "rig.toml"
    path.write_text(text)
    with pytest.raises(ConfigError) as info:
        load_rig(str(path))
    msg = str(info.value)
    assert "\n" not in msg
    return msg


def _set_error(*assignments: str, rig: str = "single") -> str:
    with pytest.raises(ConfigError) as info:
        with_assignments(load_rig(rig), [parse_assignment(a) for a in assignments])
    msg = str(info.value)
    assert "\n" not in msg
    return msg


# --- item 5: unknown names ----------------------------------------------------------------


@pytest.mark.parametrize(
    ("edit", "needles"),
    [
        # a key of [plant] written at the top level of the file
        (
            lambda t: "cart_mass = 1.3\n" + t,
            ["unknown key 'cart_mass'", "'cart_mass_kg' in [plant]"],
        ),
        # a typo'd key inside [plant]: "has no key", not "missing the key"
        (
            lambda t: t.replace("cart_mass_kg = 1.096", "cart_mass = 1.096"),
            ["[plant] has no key 'cart_mass'", "did you mean 'cart_mass_kg'"],
        ),
        (
            lambda t: t.replace("watchdog_ms = 50", "watchdog_ms = 50\nwatchdog = 200"),
            ["[safety] has no key 'watchdog'", "did you mean 'watchdog_ms'"],
        ),
        (
            lambda t: t + "\n[rails]\nstop_m = 0.4\n",
            ["unknown table [rails]", "did you mean [rail]"],
        ),
        (
            lambda t: t.replace("mass_kg = 0.109", "mas_kg = 0.109"),
            ["[[plant.links]] #0 has no key 'mas_kg'", "did you mean 'mass_kg'"],
        ),
        (
            lambda t: t.replace('unit = "rad"', 'unit = "rad"\ncount_per_unit = 3'),
            ["[[encoders]] #1 has no key 'count_per_unit'", "did you mean 'counts_per_unit'"],
        ),
        (
            lambda t: t.replace("rk4_hz = 1000", "rk4 = 1000"),
            ["[sim] has no key 'rk4'", "did you mean 'rk4_hz'"],
        ),
        (
            lambda t: t + "\n[[disturbance.pulse]]\nt_start_s = 1\nwidth_s = 0.1\nforce = 1\n",
            ["[[disturbance.pulse]] #0 has no key 'force'", "did you mean 'force_N'"],
        ),
    ],
)
def test_unknown_names_in_the_file_are_errors_with_a_hint(
    tmp_path: Path, edit: Any, needles: list[str]
) -> None:
    text = edit((PRESET_DIR / "single.toml").read_text())
    msg = _file_error(tmp_path, text)
    assert str(tmp_path / "rig.toml") in msg
    for needle in needles:
        assert needle in msg, msg


@pytest.mark.parametrize(
    ("assignment", "needles"),
    [
        ("plnt.cart_mass_kg=1.3", ["--set plnt.cart_mass_kg", "unknown table [plnt]", "[plant]"]),
        ("safety.watchdog=200", ["--set safety.watchdog", "did you mean 'watchdog_ms'"]),
        ("plant.links.0.mas_kg=1", ["[[plant.links]] #0 has no key 'mas_kg'", "'mass_kg'"]),
        ("pidnnc.history_init=frist-sample", ["history_init", "did you mean 'first-sample'"]),
    ],
)
def test_unknown_set_paths_are_errors_with_a_hint(assignment: str, needles: list[str]) -> None:
    msg = _set_error(assignment)
    for needle in needles:
        assert needle in msg, msg


# --- item 5: types, finiteness, ranges ------------------------------------------------------


@pytest.mark.parametrize(
    ("assignment", "needle"),
    [
        ("safety.max_step_m=nan", "[safety] max_step_m must be a finite number, got nan"),
        ('safety.max_step_m="big"', "[safety] max_step_m must be a number, got 'big'"),
        ("safety.max_step_rad=inf", "[safety] max_step_rad must be a finite number, got inf"),
        ("safety.stop_ramp_s=nan", "[safety] stop_ramp_s must be a finite number"),
        ("safety.theta_max_rad=1e9", "[safety] theta_max_rad must be in (0, pi/2] rad"),
        ("safety.u_max_mps2=1e6", "[safety] u_max_mps2 must be in (0, 2147] m/s^2"),
        ("sim.rk4_hz=1e8", "[sim] rk4_hz must be in [1000, 100000] Hz"),
        ("safety.feedback_timeout_periods=2.5", "feedback_timeout_periods must be an integer"),
        ("rig.node_id=true", "[rig] node_id must be an integer, got True"),
        ("lqr.q_diag=[1, 2, nan, 4]", "[lqr] q_diag[2] must be a finite number"),
        ("sim.encoder_offset_counts=[0, 1e3]", "encoder_offset_counts[1] must be an integer"),
        ("servo.bandwidth_hz=-inf", "[servo] bandwidth_hz must be a finite number, got -inf"),
        ("rail.stop_m=0.3", "[rail] needs soft_limit_m < limit_switch_m < stop_m"),
        ("pidnnc.eta=1e300", "[pidnnc] eta must be in"),
        ("pidnnc.nodes=PX", "[pidnnc] nodes must name each of I, P, D"),
    ],
)
def test_bad_values_are_one_line_naming_table_and_key(assignment: str, needle: str) -> None:
    msg = _set_error(assignment)
    assert msg.startswith(f"--set {assignment.split('=')[0]}: "), msg
    assert needle in msg, msg


def test_a_bad_plant_value_is_reported_as_plant_not_model() -> None:
    msg = _set_error("plant.links.0.mass_kg=-1")
    assert "[[plant.links]] #0 mass_kg must be in" in msg and "model" not in msg
    msg = _set_error("plant.cart_mass_kg=nan")
    assert "[plant] cart_mass_kg" in msg and "[model]" not in msg


def test_a_bad_file_value_names_the_file_and_the_key() -> None:
    doc = tomllib.loads(MINIMAL_SINGLE.replace("theta_max_rad = 0.5", "theta_max_rad = nan"))
    with pytest.raises(ConfigError, match=r"^unit\.toml: \[safety\] theta_max_rad must be a fin"):
        parse_rig(doc, "unit.toml")


@pytest.mark.parametrize(
    ("table", "needle"),
    [
        ('kind = "mute"\nt = 1.0\nbogus = 1', "[[fault]] #0: mute: unknown key(s) bogus"),
        ('kind = "jam"\nt = 1.0', "[[fault]] #0"),
        ('kind = "drop"\np = 2.0', "[[fault]] #0"),
        ("t = 1.0", "[[fault]] #0"),
    ],
)
def test_a_bad_fault_table_is_refused_when_the_file_is_read(table: str, needle: str) -> None:
    """Every command that reads the rig refuses it (hil design and doctor too), not only
    the ones that build a simulated card."""
    doc = tomllib.loads(MINIMAL_SINGLE + "\n[[fault]]\n" + table + "\n")
    with pytest.raises(ConfigError) as err:
        parse_rig(doc, "unit.toml")
    assert str(err.value).startswith("unit.toml: ") and needle in str(err.value)
    assert "\n" not in str(err.value)


def test_a_good_fault_table_is_accepted_when_the_file_is_read() -> None:
    doc = tomllib.loads(MINIMAL_SINGLE + '\n[[fault]]\nkind = "mute"\nt = 1.0\n')
    assert parse_rig(doc, "unit.toml").tables["fault"]


def test_every_key_of_the_presets_is_in_the_schema_and_the_docs_table() -> None:
    for name in ("single", "double"):
        doc = tomllib.loads((PRESET_DIR / f"{name}.toml").read_text())
        assert set(doc) <= set(RIG_SCHEMA.keys)
    table = range_table_markdown()
    assert "`[safety] feedback_timeout_periods`" in table
    assert table in DOCS.read_text(), "docs/rig-file.md: paste range_table_markdown()"


# --- item 3: blind driving is bounded by the card watchdog ------------------------------------


def test_feedback_timeout_must_be_shorter_than_the_card_watchdog() -> None:
    # 10 periods of 5 ms = 50 ms = the preset watchdog: a tie is refused as well
    msg = _set_error("safety.feedback_timeout_periods=10")
    assert msg.startswith("--set safety.feedback_timeout_periods: ")
    assert "feedback_timeout_periods = 10" in msg and "watchdog_ms = 50 ms" in msg
    msg = _set_error("safety.feedback_timeout_periods=100000000")
    assert "feedback_timeout_periods = 100000000" in msg and "watchdog_ms = 50" in msg
    # lowering the watchdog under the timeout is blamed on the watchdog
    msg = _set_error("safety.watchdog_ms=10")
    assert msg.startswith("--set safety.watchdog_ms: ") and "watchdog_ms = 10 ms" in msg
    ok = with_assignments(load_rig("single"), [("safety.feedback_timeout_periods", 9)])
    assert ok.safety.feedback_timeout_periods * ok.period_s < ok.safety.watchdog_ms / 1000.0
    ok = with_assignments(
        load_rig("single"),
        [("safety.feedback_timeout_periods", 21), ("safety.watchdog_ms", 109)],
    )
    assert ok.safety.feedback_timeout_periods == 21


# --- issue 19: blind driving is bounded by the rig's physics -----------------------------------


def test_the_blind_interval_is_bounded_by_the_rail_and_u_max() -> None:
    """½·u_max·t² ≤ limit_switch_m − soft_limit_m: 0.1095 s on the single preset
    (u_max 10 m/s², 6 cm from the soft limit to the switch)."""
    from hil.rig.validate import blind_interval_max_s

    rig = load_rig("single")
    t_max = blind_interval_max_s(10.0, 0.36, 0.30)
    assert t_max == pytest.approx(0.10954, abs=1e-5)
    # The reproduction: a 5 s watchdog, 999 periods of held commands.
    msg = _set_error("safety.watchdog_ms=5000", "safety.feedback_timeout_periods=999")
    assert msg.startswith("--set safety.watchdog_ms: ")
    assert "5000 ms of driving blind" in msg and "109.5 ms" in msg and "u_max_mps2 = 10" in msg
    # the watchdog alone: 110 ms is too long, 109 ms is not
    msg = _set_error("safety.watchdog_ms=110")
    assert "[safety] watchdog_ms gives 110 ms" in msg and "limit_switch_m - soft_limit_m" in msg
    ok = with_assignments(rig, [("safety.watchdog_ms", 109)])
    assert 0.5 * 10.0 * 0.109**2 <= 0.36 - 0.30 + 1e-12 and ok.safety.watchdog_ms == 109
    # the host's hold is bounded too: it must be shorter than the watchdog (above), and so
    # 22 periods = 110 ms need a watchdog beyond the bound. A rail with more room allows it.
    wide = with_assignments(
        rig,
        [
            ("rail.soft_limit_m", 0.2),
            ("safety.watchdog_ms", 170),
            ("safety.feedback_timeout_periods", 33),
        ],
    )
    assert wide.safety.watchdog_ms == 170  # sqrt(2 * 0.16 / 10) = 178.9 ms
    # a faster command clamp shortens the bound: u_max 12 gives 100 ms
    msg = _set_error("safety.u_max_mps2=12", "safety.watchdog_ms=101")
    assert "100.0 ms" in msg
    # the double preset (u_max 12, the same rail) passes with its 50 ms watchdog
    assert load_rig("double").safety.watchdog_ms == 50


# --- item 6: model mismatch from the command line ---------------------------------------------


def test_set_plant_is_a_mismatch_the_design_keeps_the_nominal_plant() -> None:
    nominal = load_rig("single")
    k_nominal = lqr_design(nominal).gains
    # the cart mass does not enter the acceleration-input design; a link's COM does
    for assignment in ("plant.cart_mass_kg=1.3", "plant.links.0.com_m=0.3"):
        rig = with_assignments(nominal, [parse_assignment(assignment)])
        assert gains_for(rig, "designed") == k_nominal, assignment
        assert rig.design_table() == nominal.table("plant")
    rig = with_assignments(nominal, [parse_assignment("plant.cart_mass_kg=1.3")])
    assert sim_params(rig).plant.cart_mass_kg == 1.3
    assert rig.design_table()["cart_mass_kg"] == 1.096
    rig = with_assignments(nominal, [parse_assignment("plant.links.0.com_m=0.3")])
    assert sim_params(rig).plant.links[0].com_m == 0.3
    assert build_controller("lqr", rig).describe()["K"] == list(k_nominal)


def test_set_model_changes_the_design_and_not_the_plant() -> None:
    nominal = load_rig("single")
    k_nominal = np.asarray(lqr_design(nominal).gains)
    rig = with_assignments(nominal, [parse_assignment("model.cart_mass_kg=1.3")])
    assert rig.design_table()["cart_mass_kg"] == 1.3
    assert sim_params(rig).plant.cart_mass_kg == 1.096
    rig = with_assignments(nominal, [parse_assignment("model.links.0.com_m=0.3")])
    k = np.asarray(lqr_design(rig).gains)
    assert not np.allclose(k, k_nominal)
    assert sim_params(rig).plant.links[0].com_m == 0.25
    # both: a designed-for change of the true rig is no mismatch
    both = with_assignments(
        nominal,
        [parse_assignment(a) for a in ("plant.links.0.com_m=0.3", "model.links.0.com_m=0.3")],
    )
    assert np.allclose(np.asarray(lqr_design(both).gains), k)
    assert sim_params(both).plant.links[0].com_m == 0.3


def test_a_rig_with_its_own_model_keeps_it(tmp_path: Path) -> None:
    text = (PRESET_DIR / "double.toml").read_text()
    model = text[text.index("[plant]") : text.index("[servo]")].replace("plant", "model")
    path = tmp_path / "mismatch.toml"
    path.write_text(text + "\n" + model.replace("cart_mass_kg = 1.32", "cart_mass_kg = 1.5"))
    rig = with_assignments(load_rig(str(path)), [("plant.cart_mass_kg", 2.0)])
    assert rig.design_table()["cart_mass_kg"] == 1.5
    assert sim_params(rig).plant.cart_mass_kg == 2.0


# --- item 7: the presets start bumpless -----------------------------------------------------------


def _u0(rig_name: str, *assignments: str) -> float:
    rig = with_assignments(load_rig(rig_name), [parse_assignment(a) for a in assignments])
    ctl = build_controller("pidnnc", rig)
    assert isinstance(ctl, Pidnnc)
    angle = 0.05
    y = np.array([0.0] + [angle] * rig.n_links)
    state = np.zeros(rig.n_states)
    state[2::2] = angle
    return float(ctl.step(Measurement(k=0, t_s=0.0, y=y, x_hat=state)).u)


@pytest.mark.parametrize("name", ["single", "double"])
def test_presets_start_bumpless_and_the_paper_history_stays_available(name: str) -> None:
    rig = load_rig(name)
    assert rig.table("pidnnc")["history_init"] == "first-sample"
    K = np.asarray(lqr_design(rig).gains)
    state = np.zeros(rig.n_states)
    state[2::2] = 0.05
    u_lqr = float(-K @ state)
    u0 = _u0(name)
    assert math.isclose(u0, u_lqr, rel_tol=1e-9, abs_tol=1e-9)  # no kick: the LQR's u
    assert abs(u0) < rig.safety.u_max_mps2
    paper = _u0(name, "pidnnc.history_init=paper")
    assert abs(paper) > 10 * rig.safety.u_max_mps2  # the jolt the issue measured
