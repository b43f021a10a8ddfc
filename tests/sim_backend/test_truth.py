"""Tests of sim_backend.truth.Truth: the /sim/truth payload."""

from __future__ import annotations

import dataclasses
import json

from sim_backend.truth import Truth


def test_to_dict_has_every_field_in_order_and_is_json_ready() -> None:
    t = Truth(1.5, 0.1, -0.2, (0.3, 0.4), (-0.5, 0.6), 2.5, -3.5, True, 1, False, True, 0.7)
    d = t.to_dict()
    assert list(d) == [f.name for f in dataclasses.fields(Truth)]
    assert d["theta_rad"] == [0.3, 0.4] and d["thetadot_radps"] == [-0.5, 0.6]
    assert json.loads(json.dumps(d)) == d
    assert Truth(**{**d, "theta_rad": (0.3, 0.4), "thetadot_radps": (-0.5, 0.6)}) == t


def test_to_dict_is_asdict_key_for_key_in_order() -> None:
    # once an import-time check of sim_backend.truth (a cost every process paid)
    t = Truth(0.5, 0.1, -0.2, (0.3, 0.4), (-0.5, 0.6), 1.5, -2.5, True, -1, True, False, 0.7)
    ref = dataclasses.asdict(t)
    ref["theta_rad"] = list(t.theta_rad)
    ref["thetadot_radps"] = list(t.thetadot_radps)
    assert list(t.to_dict().items()) == list(ref.items())
    single = Truth(0.0, 0.0, 0.0, (0.1,), (0.2,), 0.0, 0.0, False, 0, False, False)
    assert single.to_dict()["theta_rad"] == [0.1] and single.to_dict()["v_ref_mps"] == 0.0
