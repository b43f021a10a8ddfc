"""Fixtures shared by every test package: the C card firmware, built once per session
(tests/sim_backend for the conformance suite, tests/hil/run for hil run and hil sim)."""

from __future__ import annotations

from pathlib import Path

import pytest

from firmware_protocol import c_build


@pytest.fixture(scope="session")
def c_library(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The C card firmware as a host shared library, built warning-free into a tmp dir
    (skips the test where no C compiler exists)."""
    if c_build.find_compiler() is None:
        pytest.skip("no C compiler ($CC, cc, gcc or clang) on this machine")
    return c_build.build_shared(tmp_path_factory.mktemp("c_firmware"), werror=True)
