"""A campaign's controller of one's own (``[base] controller = "FILE.py:Class"``):
its path made absolute (every worker loads it by that path) and its declared settings
put into the campaign's rig with their defaults, so that ``[[parameter]]`` and ``[set]``
can vary them as ``controller.<name>.<key>`` like any other rig value."""

from __future__ import annotations

from collections.abc import MutableMapping
from pathlib import Path
from typing import Any

__all__ = ["prepare_controller"]


def prepare_controller(ref: str, rig_doc: MutableMapping[str, Any], base_dir: Path | None) -> str:
    """The campaign's controller reference, absolute, after adding its settings' defaults
    to ``rig_doc``'s ``[controller.<name>]`` (keys already there are kept).

    Raises:
        ConfigError: the controller cannot be resolved (one line).
    """
    from hil.control.controllers.plugin import Plugin

    plugin = Plugin.load(ref, base_dir=base_dir, where="[base] controller")
    if plugin.builtin:
        return ref  # their settings are [base]'s gains, eta and eta_mode, as before
    ref = plugin.resolved.ref
    table = rig_doc.setdefault("controller", {}).setdefault(plugin.name, {})
    for key, spec in plugin.settings.items():
        value = getattr(spec, "default", None)
        if value is not None and key not in table:
            table[key] = list(value) if isinstance(value, tuple) else value
    if not table:
        del rig_doc["controller"][plugin.name]
        if not rig_doc["controller"]:
            del rig_doc["controller"]
    return ref
