"""Suite-wide fixtures."""

from __future__ import annotations

import os
from collections.abc import Iterator

import pytest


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
