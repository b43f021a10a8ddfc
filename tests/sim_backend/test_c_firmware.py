"""The host build of the C firmware: building, loading, and what is specific to the
ctypes glue (sim_backend.c_firmware). Its behaviour is tested, against the Python
firmware's, in test_conformance.py."""

from __future__ import annotations

import math
from pathlib import Path

import pytest

from firmware_protocol import c_build, encode
from firmware_protocol import messages as m
from sim_backend.c_firmware import LIBRARY_ENV, CFirmware, CFirmwareUnavailable, load_library
from sim_backend.firmware import CardFirmware
from tests.sim_backend.sim_fixtures import make_params


def test_no_compiler_fails_with_one_clear_line(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    monkeypatch.delenv(LIBRARY_ENV, raising=False)
    monkeypatch.delenv("CC", raising=False)
    monkeypatch.setenv("PATH", str(tmp_path))  # no cc, gcc, clang here
    monkeypatch.setenv("HIL_CACHE_DIR", str(tmp_path / "cache"))
    with pytest.raises(CFirmwareUnavailable) as info:
        CFirmware(make_params())
    text = str(info.value)
    assert text.startswith("--firmware c needs a C compiler") and "\n" not in text
    # The Python firmware does not care.
    CardFirmware(make_params())


def test_a_bad_cc_is_reported_as_missing(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    monkeypatch.setenv("CC", str(tmp_path / "no-such-cc"))
    assert c_build.find_compiler() is None


def test_prebuilt_library_from_the_environment(
    monkeypatch: pytest.MonkeyPatch, c_library: Path, tmp_path: Path
) -> None:
    monkeypatch.setenv(LIBRARY_ENV, str(c_library))
    monkeypatch.setenv("PATH", str(tmp_path))  # a compiler is not needed then
    fw = CFirmware(make_params())
    assert fw.handle(*encode(m.Hello(), 1))
    monkeypatch.setenv(LIBRARY_ENV, str(tmp_path / "missing.so"))
    with pytest.raises(CFirmwareUnavailable, match="cannot load"):
        load_library()


def test_build_is_cached_by_source_hash(c_library: Path, tmp_path: Path) -> None:
    first = c_build.build_shared(tmp_path, werror=True)
    mtime = first.stat().st_mtime_ns
    assert c_build.build_shared(tmp_path, werror=True) == first
    assert first.stat().st_mtime_ns == mtime  # not rebuilt
    assert first.name == c_library.name  # same sources and flags, same name
    other = c_build.build_shared(tmp_path, werror=True, extra_flags=["-DHIL_TEST_FLAG=1"])
    assert other != first
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted([first.name, other.name])


def test_build_failure_is_reported(tmp_path: Path) -> None:
    if c_build.find_compiler() is None:
        pytest.skip("no C compiler ($CC, cc, gcc or clang) on this machine")
    with pytest.raises(c_build.CBuildError, match="building the C firmware failed"):
        c_build.build_shared(tmp_path, extra_flags=["--no-such-option-hil"])
    assert list(tmp_path.iterdir()) == []  # no half-written library left


def test_an_exception_in_the_hal_reaches_the_caller(c_library: Path) -> None:
    fw = CFirmware(make_params(noise_counts=1.0), library=c_library)
    fw._rng = None  # type: ignore[assignment]  # encoder noise without a generator
    with pytest.raises(ValueError, match="numpy Generator"):
        fw.handle(*encode(m.Sync(0), 1))
    # and the card is still usable afterwards
    assert fw.handle(*encode(m.Hello(), 1))


def test_scripted_lockstep_run_equals_the_python_firmware(c_library: Path) -> None:
    def run(fw: CardFirmware | CFirmware) -> list[tuple[int, bytes]]:
        out = []
        for msg in (m.Hello(), m.SetWatchdog(50), m.AxisEnable(1, 1)):
            out += fw.handle(*encode(msg, 1))
        for k in range(400):
            out += fw.handle(*encode(m.Sync(k), 1))
            if k < 300:
                setpoint = round(3e6 * math.sin(k / 20))
                out += fw.handle(*encode(m.Command(k, 0, m.CommandMode.ACCELERATION, setpoint), 1))
        for msg in (m.ClearFault(1), m.EStop(3)):
            out += fw.handle(*encode(msg, 1))
        return out

    kw = {"seed": 3, "initial_state": 0.05}
    py = CardFirmware(make_params(noise_counts=0.5), **kw)  # type: ignore[arg-type]
    c = CFirmware(make_params(noise_counts=0.5), library=c_library, **kw)  # type: ignore[arg-type]
    a, b = run(py), run(c)
    assert len(a) > 2000 and a == b
    assert py.stats == c.stats
    assert [(e.t_s, e.kind, e.message) for e in py.events] == [
        (e.t_s, e.kind, e.message) for e in c.events
    ]
    assert py.truth() == c.truth()
