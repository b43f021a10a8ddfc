"""Live tuning from Foxglove: the live view's parameters (foxglove-sdk's
``Capability.Parameters``), answered by the run's :class:`hil.control.tuning.Tuner`.

Foxglove's Parameters panel lists the run's tunable settings (their rig-file names,
``pidnnc.eta``, ``lqr.r``, ``safety.u_max_mps2``, ...; :data:`hil.control.tuning.TUNABLES`)
with the values in force, and sets them. foxglove-sdk calls
:meth:`TuningParameters.on_get_parameters` and :meth:`TuningParameters.on_set_parameters`
on its own threads; a set goes to
:meth:`~hil.control.tuning.Tuner.request` (checked against the rig schema, an LQR
re-designed there, on the SDK's thread), and the answer is the value the setting has
then: the new one, in force from the next cycle boundary, or, refused, the old one, with
an error status (``publish_status``, shown by Foxglove) that says why. The SDK sends the
answer to the client that asked and to the clients subscribed to those parameters.

Before the run starts and after it ends no tuner is attached: a get lists nothing, and a
set is refused with a status.
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable
from typing import Any

from hil.control.tuning import TUNABLES, Tuner

__all__ = ["TuningParameters"]

log = logging.getLogger(__name__)


class TuningParameters:
    """foxglove-sdk ``ServerListener``: the subscriptions (handed on to ``listener``) and
    the run's tunable settings as parameters.

    Args:
        listener: the live view's own listener (``on_subscribe``, ``on_unsubscribe``).
        foxglove: the ``foxglove`` module (imported by the live view).
    """

    def __init__(self, listener: Any, foxglove: Any) -> None:
        self._listener = listener
        self._fox = foxglove
        self._tuner: Tuner | None = None
        self._lock = threading.Lock()
        #: the server, for its status messages (set once it is started)
        self.server: Any = None

    def attach(self, tuner: Tuner | None) -> None:
        """The run's tuner (None: no run to tune, before it or after it)."""
        with self._lock:
            self._tuner = tuner

    def on_subscribe(self, client: Any, channel: Any) -> None:
        self._listener.on_subscribe(client, channel)

    def on_unsubscribe(self, client: Any, channel: Any) -> None:
        self._listener.on_unsubscribe(client, channel)

    def _parameter(self, name: str, value: Any) -> Any:
        fox = self._fox
        if value is None:
            return fox.Parameter(name)  # unset (e.g. eta_max not given)
        kind = TUNABLES[name].kind if name in TUNABLES else ""
        if kind == "number":
            return fox.Parameter(name, value=float(value), type=fox.ParameterType.Float64)
        if kind == "numbers":
            values = [float(v) for v in value]
            return fox.Parameter(name, value=values, type=fox.ParameterType.Float64Array)
        return fox.Parameter(name, value=value)

    def on_get_parameters(
        self, client: Any, param_names: list[str], request_id: str | None = None
    ) -> list[Any]:
        """The settings asked for (all of them for an empty list), as in force."""
        try:
            with self._lock:
                tuner = self._tuner
            if tuner is None:
                return []
            values = tuner.values()
            names = [n for n in (param_names or list(values)) if n in values]
            return [self._parameter(n, values[n]) for n in names]
        except Exception as err:  # never into the SDK's thread: the view goes on
            log.warning("live tuning: answering a get: %s", err)
            return []

    def on_set_parameters(
        self, client: Any, parameters: list[Any], request_id: str | None = None
    ) -> list[Any]:
        """Each change asked for, to the tuner; the answer is the value each has now."""
        out: list[Any] = []
        try:
            with self._lock:
                tuner = self._tuner
            source = f"foxglove client {getattr(client, 'id', '?')}"
            for p in parameters:
                name = str(p.name)
                if tuner is None:
                    self._status(f"{name}: no run to tune (it has not started, or it ended)")
                    out.append(self._fox.Parameter(name))
                    continue
                verdict = tuner.request(name, p.get_value(), source=source)
                if not verdict.accepted:
                    self._status(f"{name} not changed: {verdict.reason}")
                out.append(self._parameter(name, verdict.value))
        except Exception as err:  # never into the SDK's thread: the view goes on
            log.warning("live tuning: answering a set: %s", err)
        return out

    def _status(self, message: str) -> None:
        server = self.server
        if server is None:
            return
        publish: Callable[..., None] = server.publish_status
        try:
            publish(message, self._fox.StatusLevel.Error)
        except Exception as err:
            log.warning("live tuning: a status message: %s", err)
