"""Host-level errors and the CLI's documented exit codes."""

from __future__ import annotations

from enum import IntEnum, unique

from drivers.errors import (
    BackendUnavailable,
    CardError,
    CardFault,
    CardTimeout,
    HilError,
    ProtocolError,
    ProtocolMismatch,
)

__all__ = [
    "EXIT_CODE_SUMMARY",
    "BackendUnavailable",
    "CardError",
    "CardFault",
    "CardTimeout",
    "ConfigError",
    "DisableFailed",
    "ExitCode",
    "HilError",
    "Interrupted",
    "NoCard",
    "NotCaught",
    "ProtocolError",
    "ProtocolMismatch",
    "SafetyStop",
    "exit_code_for",
]


class ConfigError(HilError):
    """A rig file, campaign file or command-line value is invalid."""


class SafetyStop(HilError):
    """A host-side safety trip stopped the run. ``kind`` names the trip."""

    def __init__(self, kind: str, message: str) -> None:
        super().__init__(f"{kind}: {message}")
        self.kind = kind
        self.message = message


class Interrupted(HilError):
    """Ctrl-C, SIGTERM, SIGHUP, SIGQUIT or Ctrl-Z stopped the run (exit code 130)."""


class NoCard(CardTimeout):
    """No card answered the handshake: nothing was enabled (exit code 4, event
    ``no_card``)."""


class DisableFailed(HilError):
    """The end of a run could not confirm the drive disabled: the disable was lost or
    refused (exit code 8, event ``disable_failed``). ``estop_acked`` tells whether the
    EStop sent after it was acknowledged (the drive is then off, with ESTOP latched);
    if not, only the card's own watchdog stands between the rig and a running drive.
    The error that ended the run before, if any, is the ``__cause__``."""

    def __init__(self, message: str, *, estop_acked: bool) -> None:
        super().__init__(message)
        self.estop_acked = estop_acked


class NotCaught(SafetyStop):
    """``--start catch``: the run ended without the pendulum ever being raised into the
    capture window, so the drive was never enabled; or ``--start swing-up``: the swing-up
    never brought it there (exit code 9, event ``not_caught``).
    Its text is the message alone: "the pendulum was not raised into the capture window
    in N s"."""

    def __init__(self, message: str) -> None:
        HilError.__init__(self, message)
        self.kind = "not_caught"
        self.message = message


@unique
class ExitCode(IntEnum):
    """Exit codes of the ``hil`` CLI (documented in README)."""

    OK = 0
    FAILURE = 1  # generic error, or `replay --verify` found a divergence
    USAGE = 2  # bad command line or config file
    BACKEND_UNAVAILABLE = 3
    CARD_TIMEOUT = 4
    PROTOCOL = 5  # malformed traffic or handshake mismatch
    CARD_FAULT = 6  # the card reported a fault or limit switch
    SAFETY_STOP = 7  # a host-side safety trip
    DISABLE_FAILED = 8  # the drive's disable was not acknowledged at the end (EStop sent)
    NOT_CAUGHT = 9  # --start catch: the pendulum was never raised into the capture window
    INTERRUPTED = 130  # Ctrl-C, SIGTERM, SIGHUP, SIGQUIT or Ctrl-Z


#: A few words per exit code, for ``hil --help`` (README's table has the long form).
EXIT_CODE_SUMMARY: dict[ExitCode, str] = {
    ExitCode.OK: "ok",
    ExitCode.FAILURE: "failure",
    ExitCode.USAGE: "usage/config error",
    ExitCode.BACKEND_UNAVAILABLE: "backend unavailable",
    ExitCode.CARD_TIMEOUT: "card timeout",
    ExitCode.PROTOCOL: "protocol error or mismatch",
    ExitCode.CARD_FAULT: "card fault",
    ExitCode.SAFETY_STOP: "safety stop",
    ExitCode.DISABLE_FAILED: "drive disable not acknowledged (EStop sent)",
    ExitCode.NOT_CAUGHT: "pendulum never brought into the capture window (--start)",
    ExitCode.INTERRUPTED: "interrupted",
}


def exit_code_for(err: BaseException) -> ExitCode:
    """Map an exception to the CLI exit code documented in README."""
    # First: whatever else went wrong, a drive not confirmed off is what the operator
    # has to hear about.
    if isinstance(err, DisableFailed):
        return ExitCode.DISABLE_FAILED
    if isinstance(err, ConfigError):
        return ExitCode.USAGE
    if isinstance(err, BackendUnavailable):
        return ExitCode.BACKEND_UNAVAILABLE
    if isinstance(err, CardTimeout):
        return ExitCode.CARD_TIMEOUT
    if isinstance(err, ProtocolError | ProtocolMismatch):
        return ExitCode.PROTOCOL
    if isinstance(err, CardFault):
        return ExitCode.CARD_FAULT
    if isinstance(err, NotCaught):
        return ExitCode.NOT_CAUGHT
    if isinstance(err, SafetyStop):
        return ExitCode.SAFETY_STOP
    if isinstance(err, KeyboardInterrupt | Interrupted):
        return ExitCode.INTERRUPTED
    return ExitCode.FAILURE
