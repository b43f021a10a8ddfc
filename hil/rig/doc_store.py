"""A rig file's TOML document, kept on disk for the next process (issue #24).

Importing tomllib costs ~32 M instructions (it compiles its regular expressions at
import) and parsing a preset ~3 M more, in every ``hil run`` of a ~880 M start-up;
the document of a given text is always the same. :func:`document` keeps tomllib's
answer as JSON in hil's cache directory (:func:`firmware_protocol.c_build.cache_dir`:
``$HIL_CACHE_DIR``, else ``$XDG_CACHE_HOME/hil``, else ``~/.cache/hil``;
``HIL_CACHE_DIR=off``: nothing kept), one ``rig-*.json`` file per text, named by a
SHA-256 of it and holding the text itself: an entry is taken only for the very text it
was made from. Only a document that JSON gives back exactly is kept (tables, arrays,
strings, booleans, integers and floats, which JSON writes by their shortest repr and
reads back to the same double; TOML's dates and times are not kept). The document is
then checked like any other (:func:`hil.rig.config.parse_rig`): the store only saves
tomllib's work. An unreadable, foreign or stale entry is not an error, nor a directory
that cannot be written: tomllib is asked.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Any, Final

from firmware_protocol import c_build

#: Bump when the stored file's layout changes.
FORMAT: Final = 1


def document(text: str) -> dict[str, Any]:
    """``tomllib.loads(text)``, from the store when it holds this text.

    Raises:
        tomllib.TOMLDecodeError: the text is not TOML (not stored).
    """
    path = _entry(text)
    if path is not None:
        try:
            entry = json.loads(path.read_text(encoding="utf-8"))
        except (OSError, ValueError):
            entry = None
        if (
            isinstance(entry, dict)
            and entry.get("format") == FORMAT
            and entry.get("text") == text
            and isinstance(entry.get("doc"), dict)
        ):
            doc: dict[str, Any] = entry["doc"]
            return doc
    import tomllib  # here: a run whose rig is stored never imports it

    doc = tomllib.loads(text)
    if path is not None and _exact_in_json(doc):
        c_build.replace_file(path, json.dumps({"format": FORMAT, "text": text, "doc": doc}))
    return doc


def _entry(text: str) -> Path | None:
    where = c_build.cache_dir(off_ok=True)
    if where is None:
        return None
    return where / f"rig-{hashlib.sha256(text.encode('utf-8')).hexdigest()[:32]}.json"


def _exact_in_json(value: Any) -> bool:
    """Whether JSON gives ``value`` back with the same types and values."""
    kind = type(value)
    if kind is dict:
        return all(type(k) is str and _exact_in_json(v) for k, v in value.items())
    if kind is list:
        return all(_exact_in_json(v) for v in value)
    return kind is str or kind is int or kind is float or kind is bool
