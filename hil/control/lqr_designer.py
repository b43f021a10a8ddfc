"""Live tuning's LQR re-design in a process of its own.

A re-design is tens of ms of Python (python-control's ``c2d`` and ``dlqr``, measured on the
single rig). On a thread of the run's process it would share the interpreter's lock with
the 200 Hz loop, which could then wait up to the switch interval (5 ms: a whole period)
for it. :class:`LqrDesigner` starts this module as a child process before the loop (the
imports of a design take ~1 s there, not in the run), and each re-design is one line of
JSON each way on its stdin and stdout, the requesting thread waiting without the lock::

    python -m hil.control.lqr_designer
    > {"A": [[...]], "B": [[...]], "q_diag": [...], "r": 1.0, "period_s": 0.005}
    < {"K": [[...]], "Ad": [[...]], "Bd": [[...]], "eigenvalues": [[re, im], ...]}
    < {"error": "design_lqr: no stabilising solution: ..."}

The design is :func:`hil.control.controllers.lqr.design_lqr`, the one of ``hil design``
(JSON keeps every float's bits: ``repr`` both ways). The child ends when its stdin
closes (:meth:`LqrDesigner.close`, or the run died).
"""

from __future__ import annotations

import json
import select
import subprocess
import sys
import threading
from typing import Any, Final

from hil.control.controllers.lqr import LqrDesign, design_lqr
from hil.errors import ConfigError
from hil.rig.config import RigConfig

__all__ = ["DESIGN_TIMEOUT_S", "LqrDesigner", "main"]

#: How long the child may take to start, or to answer one design, s.
DESIGN_TIMEOUT_S: Final = 60.0


def _frozen(a: Any) -> Any:
    import numpy as np

    arr = np.array(a, dtype=np.float64)
    arr.setflags(write=False)
    return arr


class LqrDesigner:
    """The designer's process, and a call into it (module docstring); thread-safe.

    Raises:
        ConfigError: the process did not start (or did not say it was ready in time).
    """

    def __init__(self) -> None:
        self._proc = subprocess.Popen(
            [sys.executable, "-m", "hil.control.lqr_designer"],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            text=True,
        )
        self._lock = threading.Lock()
        try:
            ready = self._read_line()
        except (OSError, TimeoutError) as err:
            self.close()
            raise ConfigError(f"live tuning: the LQR designer did not start: {err}") from err
        if ready != "ready":
            self.close()
            raise ConfigError(f"live tuning: the LQR designer did not start: {ready!r}")

    def _read_line(self) -> str:
        assert self._proc.stdout is not None
        ready, _, _ = select.select([self._proc.stdout], [], [], DESIGN_TIMEOUT_S)
        if not ready:
            raise TimeoutError(f"no answer within {DESIGN_TIMEOUT_S:.0f} s")
        line = self._proc.stdout.readline()
        if not line:
            raise OSError(f"the designer's process ended (exit {self._proc.poll()})")
        return line.strip()

    def design(self, rig: RigConfig) -> LqrDesign:
        """The LQR of ``rig`` (its ``[lqr]`` Q and R on its model), designed in the child.

        Raises:
            ConfigError: no stabilising solution, or the child gave no answer.
        """
        import numpy as np

        from hil.control.design import design_matrices

        a, b = design_matrices(rig)
        request = {
            "A": np.asarray(a, dtype=np.float64).tolist(),
            "B": np.asarray(b, dtype=np.float64).reshape(-1, 1).tolist(),
            "q_diag": list(rig.lqr.q_diag),
            "r": rig.lqr.r,
            "period_s": rig.period_s,
        }
        with self._lock:
            assert self._proc.stdin is not None
            try:
                self._proc.stdin.write(json.dumps(request) + "\n")
                self._proc.stdin.flush()
                line = self._read_line()
            except (OSError, TimeoutError) as err:
                raise ConfigError(f"the LQR designer gave no answer: {err}") from err
        try:
            answer = json.loads(line)
        except ValueError as err:
            raise ConfigError(f"the LQR designer gave no answer ({line[:80]!r})") from err
        if "error" in answer:
            raise ConfigError(str(answer["error"]))
        n = len(request["A"])
        eig = np.array([complex(re, im) for re, im in answer["eigenvalues"]])
        return LqrDesign(
            K=_frozen(np.asarray(answer["K"]).reshape(1, n)),
            Ad=_frozen(answer["Ad"]),
            Bd=_frozen(answer["Bd"]),
            eigenvalues=eig,
            period_s=rig.period_s,
            q_diag=tuple(rig.lqr.q_diag),
            r=rig.lqr.r,
            source=str(answer.get("source", "python-control")),
        )

    def close(self) -> None:
        """End the child (idempotent)."""
        proc = self._proc
        if proc.returncode is None:
            try:
                if proc.stdin is not None:
                    proc.stdin.close()  # the child's signal to end
                proc.wait(5.0)
            except (OSError, subprocess.TimeoutExpired):
                proc.kill()
                proc.wait()
        if proc.stdout is not None:
            proc.stdout.close()


def _answer(request: dict[str, Any]) -> dict[str, Any]:
    try:
        d = design_lqr(
            request["A"], request["B"], request["q_diag"], float(request["r"]), request["period_s"]
        )
    except ConfigError as err:
        return {"error": str(err)}
    except Exception as err:  # python-control's own: the parent keeps the old K
        return {"error": f"the LQR design failed: {type(err).__name__}: {err}"}
    return {
        "K": d.K.tolist(),
        "Ad": d.Ad.tolist(),
        "Bd": d.Bd.tolist(),
        "eigenvalues": [[float(v.real), float(v.imag)] for v in d.eigenvalues],
        "source": d.source,
    }


def main() -> None:
    """The child: ``ready``, then one answer a request line, until stdin closes."""
    import control  # noqa: F401  (the imports of a design, before the first)

    print("ready", flush=True)
    for line in sys.stdin:
        try:
            answer = _answer(json.loads(line))
        except (ValueError, KeyError, TypeError) as err:
            answer = {"error": f"a request the designer cannot read: {err}"}
        print(json.dumps(answer), flush=True)


if __name__ == "__main__":
    main()
