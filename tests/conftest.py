"""Suite-wide fixtures: the LQR design cache of the suite, and the C card firmware,
built once per session (tests/sim_backend for the conformance suite, tests/hil/run for
hil run and hil sim)."""

from __future__ import annotations

import os
from collections.abc import Iterator
from pathlib import Path

import pytest

from firmware_protocol import c_build


@pytest.fixture(autouse=True, scope="session")
def _design_cache_dir(tmp_path_factory: pytest.TempPathFactory) -> Iterator[None]:
    """The LQR design cache (hil.control.design_cache) of the suite: a directory of its own,
    so that tests neither read nor write the user's ~/.cache/hil. Subprocesses inherit it."""
    old = os.environ.get("HIL_CACHE_DIR")
    os.environ["HIL_CACHE_DIR"] = str(tmp_path_factory.mktemp("hil-cache"))
    yield
    if old is None:
        os.environ.pop("HIL_CACHE_DIR", None)
    else:
        os.environ["HIL_CACHE_DIR"] = old


@pytest.fixture(scope="session")
def c_library(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The C card firmware as a host shared library, built warning-free into a tmp dir
    (skips the test where no C compiler exists)."""
    if c_build.find_compiler() is None:
        pytest.skip("no C compiler ($CC, cc, gcc or clang) on this machine")
    return c_build.build_shared(tmp_path_factory.mktemp("c_firmware"), werror=True)
