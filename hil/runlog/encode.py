"""The JSON of a run log's messages: orjson on the hot path, the checks the slow way.

:func:`encode_checked` is what :class:`hil.runlog.recording.McapRecorder` falls back on
when the fast encode (``orjson.dumps(payload, default=jsonable, option=ORJSON_FAST)``,
inlined in the recorder) wrote an object's value as ``null`` or refused the payload.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping
from typing import Any, Final

import orjson

__all__ = [
    "ORJSON_FAST",
    "ORJSON_OPTIONS",
    "encode_checked",
    "jsonable",
    "sanitize_json",
    "sanitize_lenient",
]

# orjson with the stdlib encoder's acceptance rules: non-str keys converted as json does,
# dataclasses and datetimes handed to jsonable (which refuses them, as json does) instead
# of serialised natively. numpy values go through jsonable too (no OPT_SERIALIZE_NUMPY),
# so a float32 is stored as the same float64 value as with json.
ORJSON_OPTIONS: Final = (
    orjson.OPT_NON_STR_KEYS | orjson.OPT_PASSTHROUGH_DATACLASS | orjson.OPT_PASSTHROUGH_DATETIME
)
# The hot path's options: the same but for non-str keys, which cost every encode ~0.2 µs
# (a dict with one makes orjson raise, and the payload goes the slow way with them).
ORJSON_FAST: Final = orjson.OPT_PASSTHROUGH_DATACLASS | orjson.OPT_PASSTHROUGH_DATETIME


def jsonable(obj: Any) -> Any:
    """``default`` hook of the encoder: numpy arrays and scalars without importing numpy."""
    if isinstance(obj, Mapping):
        return dict(obj)
    tolist = getattr(obj, "tolist", None)
    if callable(tolist):
        return tolist()
    item = getattr(obj, "item", None)
    if callable(item):
        return item()
    if isinstance(obj, tuple | set | frozenset):
        return list(obj)
    raise TypeError(f"object of type {type(obj).__name__} is not JSON serialisable")


def sanitize_json(obj: Any) -> Any:
    """Return a copy of ``obj`` as the recorder writes it: JSON values Foxglove can type.

    An object's entry whose value is ``None`` or a non-finite float is left out; inside a
    list such a value becomes ``None`` (``null``), which keeps the indices. Also converts
    numpy arrays/scalars (anything with ``tolist()``/``item()``) and tuples to plain
    lists/values. Used on the slow path only, when a fast encode wrote a ``null``.

    Raises:
        TypeError: a value JSON cannot represent.
    """
    if isinstance(obj, dict):
        out = {}
        for key, value in obj.items():
            clean = sanitize_json(value)
            if clean is not None:
                out[key] = clean
        return out
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, list | tuple):
        return [sanitize_json(v) for v in obj]
    if obj is None or isinstance(obj, str | int | bool):
        return obj
    return sanitize_json(jsonable(obj))


def encode_checked(payload: Mapping[str, Any]) -> bytes:
    """``payload``'s JSON as the log stores it: ``None`` and non-finite floats left out
    of objects (``null`` inside arrays), what orjson refuses the stdlib's way.

    For the payloads the fast encode did not write as they must be: a null that is an
    object's value (orjson writes None, NaN and inf as null), or what that encode refused
    (non-str keys; ints beyond 64 bits, nesting deeper than 254, unserialisable objects:
    the stdlib encoder accepts it or raises as before).

    Raises:
        TypeError: a value JSON cannot represent.
    """
    try:
        data = orjson.dumps(payload, default=jsonable, option=ORJSON_OPTIONS)
    except TypeError:
        data = b":null"
    if data.find(b":null") < 0:
        return data
    if any(value is None for value in payload.values()):
        # The usual null: an optional value absent. Leaving those out and encoding again
        # costs far less than the walk.
        payload = {key: value for key, value in payload.items() if value is not None}
        try:
            data = orjson.dumps(payload, default=jsonable, option=ORJSON_OPTIONS)
        except TypeError:
            data = b":null"
        if data.find(b":null") < 0:
            return data
    clean = sanitize_json(payload)
    try:
        return orjson.dumps(clean, option=ORJSON_OPTIONS)
    except TypeError:
        encoder = json.JSONEncoder(separators=(",", ":"), allow_nan=False, default=jsonable)
        return encoder.encode(clean).encode()


def sanitize_lenient(obj: Any) -> Any:
    """Like :func:`sanitize_json`, but anything else unknown becomes ``str(obj)``.

    For configuration metadata (paths, enums), where losing a run to a type error is worse
    than a stringly value.
    """
    try:
        return sanitize_json(obj)
    except TypeError:
        pass
    if isinstance(obj, Mapping):
        return {str(k): sanitize_lenient(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple | set | frozenset):
        return [sanitize_lenient(v) for v in obj]
    value = getattr(obj, "value", None)  # Enum members
    if isinstance(value, str | int | float | bool):
        return sanitize_json(value)
    return str(obj)
