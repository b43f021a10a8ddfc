"""hil.control.design_cache: an LQR design is kept on disk, checked, and never changes a result."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from hil.control import design_cache
from hil.control.controllers.lqr import design_lqr
from hil.control.design import design_matrices
from hil.rig.config import load_rig

T = 0.005


def _inputs(kind: str = "single") -> tuple[np.ndarray, np.ndarray, tuple[float, ...], float]:
    """The design inputs of a rig of one's own: the preset with another R (a preset's own
    design is committed data, hil.control.design_data, and never reaches the cache)."""
    rig = load_rig(kind)
    a, b = design_matrices(rig)
    return a, b, tuple(rig.lqr.q_diag), 3.0 * float(rig.lqr.r)


def _files(where: Path) -> list[Path]:
    return sorted(where.glob("lqr-*.json"))


def _same(d1: object, d2: object) -> None:
    for name in ("K", "Ad", "Bd", "eigenvalues"):
        x, y = getattr(d1, name), getattr(d2, name)
        assert x.shape == y.shape and x.tobytes() == y.tobytes(), name


@pytest.fixture
def cache(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    monkeypatch.setenv("HIL_CACHE_DIR", str(tmp_path))
    return tmp_path


@pytest.mark.parametrize("kind", ["single", "double"])
def test_a_cached_design_is_bit_for_bit_the_computed_one(cache: Path, kind: str) -> None:
    a, b, q, r = _inputs(kind)
    fresh = design_lqr(a, b, q, r, T)
    (path,) = _files(cache)
    assert json.loads(path.read_text())["inputs"]["period_s"] == T
    cached = design_lqr(a, b, q, r, T)
    _same(fresh, cached)
    # and the same as without any cache at all
    os.environ["HIL_CACHE_DIR"] = "off"
    _same(fresh, design_lqr(a, b, q, r, T))


def test_other_inputs_or_library_versions_are_other_entries(
    cache: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    a, b, q, r = _inputs()
    design_lqr(a, b, q, r, T)
    design_lqr(a, b, q, r * 2.0, T)
    design_lqr(a, b, q, r, T / 2.0)
    assert len(_files(cache)) == 3
    key = design_cache.cache_key(a, b, q, r, T)
    versions = dict(design_cache._library_versions())
    monkeypatch.setattr(design_cache, "_library_versions", lambda: {**versions, "scipy": "0.0"})
    assert design_cache.cache_key(a, b, q, r, T) != key


@pytest.mark.parametrize(
    "tamper",
    [
        lambda e: e["K"][0].__setitem__(0, e["K"][0][0] * 1.001),
        lambda e: e["Ad"][0].__setitem__(1, e["Ad"][0][1] + 1e-6),
        lambda e: e["S"][1].__setitem__(1, e["S"][1][1] * 1.01),
        lambda e: e["eigenvalues"].reverse() or e["eigenvalues"][0].__setitem__(0, 0.5),
        lambda e: e["inputs"].__setitem__("r", 2.0),
        lambda e: e.pop("S"),
        lambda e: e.__setitem__("format", 0),
    ],
)
def test_an_entry_that_does_not_check_out_is_designed_afresh(cache: Path, tamper: object) -> None:
    a, b, q, r = _inputs()
    fresh = design_lqr(a, b, q, r, T)
    (path,) = _files(cache)
    entry = json.loads(path.read_text())
    tamper(entry)  # type: ignore[operator]
    path.write_text(json.dumps(entry))
    assert design_cache.load(a, b, q, r, T) is None
    _same(fresh, design_lqr(a, b, q, r, T))
    assert design_cache.load(a, b, q, r, T) is not None  # rewritten with the fresh design


def test_unreadable_or_unwritable_caches_only_cost_time(cache: Path) -> None:
    a, b, q, r = _inputs()
    fresh = design_lqr(a, b, q, r, T)
    (path,) = _files(cache)
    path.write_bytes(b"\x00not json")
    _same(fresh, design_lqr(a, b, q, r, T))
    blocker = cache / "a-file"
    blocker.write_text("")
    os.environ["HIL_CACHE_DIR"] = str(blocker / "sub")  # cannot be created
    _same(fresh, design_lqr(a, b, q, r, T))
    assert design_cache.store(a, b, q, r, T, {"K": []}) is None


def test_a_run_from_the_cache_imports_neither_control_nor_scipy_nor_matplotlib(
    cache: Path,
) -> None:
    code = (
        "import sys\n"
        "from hil.control.design import build_controller\n"
        "from hil.rig.config import load_rig, parse_rig\n"
        "for kind in ('single', 'double'):\n"
        "    tables = load_rig(kind).to_dict()['tables']\n"
        "    tables['lqr']['r'] = 3.0 * tables['lqr']['r']\n"
        "    rig = parse_rig(tables, 'own')\n"
        "    build_controller('pidnnc', rig); build_controller('lqr', rig)\n"
        "print(sorted(m for m in ('control', 'scipy', 'matplotlib') if m in sys.modules))\n"
    )
    env = {**os.environ, "HIL_CACHE_DIR": str(cache)}
    # a preset's design is committed: not even the first run needs python-control
    preset = subprocess.run(
        [sys.executable, "-c", code.replace("3.0 *", "1.0 *")],
        env=env,
        capture_output=True,
        text=True,
        check=True,
    )
    assert preset.stdout.strip() == "[]"
    first = subprocess.run(
        [sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True
    )
    assert "control" in first.stdout  # designed, and kept
    second = subprocess.run(
        [sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True
    )
    assert second.stdout.strip() == "[]"
