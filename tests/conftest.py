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


#: The terminal every test sees (issue #20): rich sizes its tables by ``COLUMNS`` where
#: the output is not a terminal (CliRunner, pipes), and colour follows these variables, so
#: the developer's terminal must not change what a test sees. Wide enough for the tables'
#: titles with a temp path in them; a test that prints a path of unknown length keeps it
#: short (a path relative to its tmp_path) or asserts on structured output.
TEST_TERMINAL = {"COLUMNS": "200", "LINES": "50"}
_COLOUR_VARIABLES = (
    "FORCE_COLOR",
    "NO_COLOR",
    "CLICOLOR_FORCE",
    "TTY_COMPATIBLE",
    "TTY_INTERACTIVE",
)


@pytest.fixture(autouse=True, scope="session")
def _fixed_terminal() -> Iterator[None]:
    """Every test, and every subprocess it starts, sees :data:`TEST_TERMINAL` and no colour
    forcing, whatever the terminal pytest runs in."""
    names = (*TEST_TERMINAL, *_COLOUR_VARIABLES)
    saved = {name: os.environ.get(name) for name in names}
    for name in _COLOUR_VARIABLES:
        os.environ.pop(name, None)
    os.environ.update(TEST_TERMINAL)
    yield
    for name, value in saved.items():
        if value is None:
            os.environ.pop(name, None)
        else:
            os.environ[name] = value


@pytest.fixture(scope="session")
def c_library(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The C card firmware as a host shared library, built warning-free into a tmp dir
    (skips the test where no C compiler exists)."""
    if c_build.find_compiler() is None:
        pytest.skip("no C compiler ($CC, cc, gcc or clang) on this machine")
    return c_build.build_shared(tmp_path_factory.mktemp("c_firmware"), werror=True)


@pytest.fixture(scope="session")
def c_sim_library(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The compiled sim (the C card on the C plant) as a host shared library, built
    warning-free into a tmp dir (skips the test where no C compiler exists)."""
    if c_build.find_compiler() is None:
        pytest.skip("no C compiler ($CC, cc, gcc or clang) on this machine")
    from sim_backend.c_bindings import build_sim_library

    return build_sim_library(tmp_path_factory.mktemp("c_sim"), werror=True)
