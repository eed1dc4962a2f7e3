"""The platform's error hierarchy (one small tree, shared by every package).

It lives in ``sim`` because ``sim`` is the bottom of the import graph: every other package may
import it. CLIs map :class:`BadInputError` to exit code 2 and every other :class:`RacingError` to 1.
"""

from __future__ import annotations


class RacingError(Exception):
    """Base class of every error the platform raises on purpose."""


class BadInputError(RacingError, ValueError):
    """Input rejected before anything runs: a spec, a file, an argument, an action.

    ``where`` names the place (file, line, field path) when it is known.
    """

    def __init__(self, message: str, *, where: str | None = None) -> None:
        self.where = where
        super().__init__(f"{where}: {message}" if where else message)


class UnknownNameError(BadInputError, KeyError):
    """A registry lookup (track, drone, model, controller) for a name that does not exist."""

    def __init__(self, kind: str, name: str, known: list[str] | tuple[str, ...]) -> None:
        self.kind, self.name, self.known = kind, name, tuple(known)
        super().__init__(f"unknown {kind} {name!r}; known {kind}s: {', '.join(sorted(known)) or '(none)'}")

    def __str__(self) -> str:  # KeyError would otherwise print the repr of the message
        return self.args[0]


class InvalidActionError(BadInputError):
    """An action that cannot be applied (NaN or infinite values, wrong shape)."""


class SimulationDivergedError(RacingError):
    """The simulation produced non-finite or absurd states."""


class SolverFailedError(RacingError):
    """An optimisation solver returned without a usable solution."""

    def __init__(self, message: str, *, status: str | int | None = None) -> None:
        self.status = status
        super().__init__(message if status is None else f"{message} (status {status})")


class LinkLostError(RacingError):
    """The link to a real or remote vehicle was lost."""


class InfrastructureError(RacingError):
    """A failure of the machinery (cluster, storage, network) rather than of the experiment; retryable."""
