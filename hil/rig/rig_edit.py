"""Write calibration results back into a rig TOML file, keeping everything else.

``hil zero --write`` and ``hil home --write`` change the ``zero_count`` of some
``[[encoders]]`` tables in place, and record in ``[calibration]`` when they ran and what
they found (checked by the schema, :mod:`hil.rig.schema`, like every other key). The file
is edited with tomlkit, which keeps its comments, order and layout (a rig file's comments
give the source of every number: rewriting it from the parsed tables would lose them).
The result is checked by loading it as a rig file again before it replaces the original
(written to a temporary file beside it, then renamed, so a crash leaves the old file or
the new one, never half of one).
"""

from __future__ import annotations

import logging
import os
import tempfile
from collections.abc import Mapping
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import tomlkit
from tomlkit.exceptions import TOMLKitError

from hil.errors import ConfigError
from hil.rig.config import PRESETS, RigConfig, load_rig

__all__ = [
    "calibration_warnings",
    "rig_file_path",
    "utc_now",
    "write_model_table",
    "write_zero_counts",
]

log = logging.getLogger(__name__)


def rig_file_path(rig_name: str) -> Path:
    """The file ``--write`` edits for ``--rig RIG_NAME``.

    Raises:
        ConfigError: a preset (``single``, ``double``) is not written over: copy it to a
            file of your rig first.
    """
    if rig_name in PRESETS:
        raise ConfigError(
            f"--write needs a rig file, not the preset '{rig_name}': copy the preset "
            f"(hil config show --rig {rig_name} --toml > myrig.toml) and pass --rig myrig.toml"
        )
    return Path(rig_name)


def utc_now() -> str:
    """Now, as ``[calibration]`` records it: ISO 8601, UTC, to the second."""
    return datetime.now(UTC).strftime("%Y-%m-%dT%H:%M:%SZ")


def calibration_warnings(rig: RigConfig) -> list[str]:
    """What a rig file's ``[calibration]`` says is missing: never zeroed, never homed
    (``hil zero --write``, ``hil home --write`` record it). Empty when both ran."""
    cal = rig.table("calibration")
    out = []
    if "zeroed_utc" not in cal:
        out.append(f"{rig.source} was never zeroed: run hil zero --write")
    if "homed_utc" not in cal:
        out.append(f"{rig.source} was never homed: run hil home --write")
    return out


def write_zero_counts(
    path: Path, zero_counts: Mapping[int, int], calibration: Mapping[str, Any] | None = None
) -> RigConfig:
    """Set ``zero_count`` of the ``[[encoders]]`` tables by index (0 = the cart) in the rig
    file ``path``, and the ``calibration`` keys of its ``[calibration]`` table (when it
    ran, what it found), keeping its comments; returns the rig file as loaded afterwards.

    Raises:
        ConfigError: the file cannot be read, parsed or written, an index has no
            ``[[encoders]]`` table, or the result is not a valid rig file.
    """
    doc = _parse(path)
    encoders = doc.get("encoders")
    if not isinstance(encoders, list):
        raise ConfigError(f"{path}: no [[encoders]] tables")
    for index, count in sorted(zero_counts.items()):
        if not 0 <= index < len(encoders):
            raise ConfigError(f"{path}: no [[encoders]] table #{index}")
        encoders[index]["zero_count"] = int(count)
    if calibration:
        table = doc.get("calibration")
        if table is None:
            table = tomlkit.table()
            doc["calibration"] = table
        for key, value in calibration.items():
            table[key] = value
    _replace(path, tomlkit.dumps(doc))
    log.info("wrote zero_count %s to %s", dict(zero_counts), path)
    return load_rig(str(path))


def _parse(path: Path) -> tomlkit.TOMLDocument:
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as err:
        raise ConfigError(f"cannot read rig file {path}: {err.strerror}") from err
    try:
        return tomlkit.parse(text)
    except TOMLKitError as err:
        raise ConfigError(f"{path}: invalid TOML: {err}") from err


def write_model_table(path: Path, model: Mapping[str, Any], comment: str = "") -> RigConfig:
    """Put ``model`` (a ``[model]`` table with its ``links`` list) into the rig file
    ``path``: the keys of an existing ``[model]`` and its ``[[model.links]]`` are set in
    place (their comments kept), a missing one is added at the end (``comment`` on its
    header line); returns the rig file as loaded afterwards.

    Raises:
        ConfigError: the file cannot be read, parsed or written, its ``[model]`` has a
            different number of links, or the result is not a valid rig file.
    """
    doc = _parse(path)
    links = list(model["links"])
    scalars = {k: v for k, v in model.items() if k != "links"}
    table = doc.get("model")
    if table is None:
        table = tomlkit.table()
        if comment:
            table.comment(comment)
        for key, value in scalars.items():
            table[key] = value
        aot = tomlkit.aot()
        for link in links:
            lt = tomlkit.table()
            for key, value in link.items():
                lt[key] = value
            aot.append(lt)
        table["links"] = aot
        doc["model"] = table
    else:
        for key, value in scalars.items():
            table[key] = value
        old = table.get("links")
        if not isinstance(old, list) or len(old) != len(links):
            raise ConfigError(f"{path}: [model] has not {len(links)} [[model.links]] tables")
        for lt, link in zip(old, links, strict=True):
            for key, value in link.items():
                lt[key] = value
    _replace(path, tomlkit.dumps(doc))
    log.info("wrote [model] to %s", path)
    return load_rig(str(path))


def _replace(path: Path, new_text: str) -> None:
    """Write ``new_text`` beside ``path``, check it is a rig file, then rename it over."""
    tmp_name = ""
    try:
        fd, tmp_name = tempfile.mkstemp(prefix=f".{path.name}.", dir=path.parent or ".")
        with os.fdopen(fd, "w", encoding="utf-8") as f:
            f.write(new_text)
        load_rig(tmp_name)  # a valid rig file, or the original stays
        os.replace(tmp_name, path)
        tmp_name = ""
    except OSError as err:
        raise ConfigError(f"cannot write rig file {path}: {err.strerror}") from err
    finally:
        if tmp_name:
            Path(tmp_name).unlink(missing_ok=True)
