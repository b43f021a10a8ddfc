"""hil.campaigns.sweep.campaign: grid order, the frozen design, [set] and the fingerprint."""

from __future__ import annotations

from hil.rig.config import load_rig
from tests.hil.campaigns.sweep.common import BASE, parse_text, random_campaign


def test_grid_size_and_point_major_order() -> None:
    c = parse_text(
        BASE.format(campaign="runs = 2")
        + """
[[parameter]]
name = "controller.eta"
values = [0.0, 1.0, 2.0]
[[parameter]]
name = "plant.cart_mass_kg"
values = [1.0, 1.2]
"""
    )
    assert c.n_runs == 3 * 2 * 2
    got = [c.run_spec(i).value_map() for i in range(c.n_runs)]
    # run_id // runs = grid point, row-major with the first parameter slowest.
    expected = [
        {"controller.eta": e, "plant.cart_mass_kg": m}
        for e in (0.0, 1.0, 2.0)
        for m in (1.0, 1.2)
        for _ in range(2)
    ]
    assert got == expected


def test_design_is_frozen_on_the_base_plant() -> None:
    nominal = random_campaign(
        '[[parameter]]\nname = "plant.cart_mass_kg"\nvalues = [2.0]\n', runs=1
    )
    doc = nominal.run_doc(nominal.run_spec(0))
    assert doc["plant"]["cart_mass_kg"] == 2.0
    assert doc["model"]["cart_mass_kg"] == load_rig("single").table("plant")["cart_mass_kg"]
    sampled = parse_text(
        BASE.format(campaign="").replace("duration_s = 1.0", 'duration_s = 1.0\ndesign = "sampled"')
        + '[[parameter]]\nname = "plant.cart_mass_kg"\nvalues = [2.0]\n'
    )
    assert "model" not in sampled.run_doc(sampled.run_spec(0))


def test_set_applies_fixed_overrides_after_the_freeze() -> None:
    c = parse_text(BASE.format(campaign="runs = 1") + "[set]\nplant.links.0.mass_kg = 0.2\n")
    doc = c.rig_doc()
    assert doc["plant"]["links"][0]["mass_kg"] == 0.2
    assert doc["model"]["links"][0]["mass_kg"] == 0.109


def test_fingerprint_ignores_execution_settings_only() -> None:
    c1 = random_campaign('[[parameter]]\nname = "controller.eta"\nvalues = [1.0]\n', runs=1)
    c2 = parse_text(
        BASE.format(campaign="runs = 1\nbatch_size = 99")
        + '[[parameter]]\nname = "controller.eta"\nvalues = [1.0]\n'
    )
    c3 = random_campaign('[[parameter]]\nname = "controller.eta"\nvalues = [2.0]\n', runs=1)
    assert c1.fingerprint() == c2.fingerprint()
    assert c1.fingerprint() != c3.fingerprint()
