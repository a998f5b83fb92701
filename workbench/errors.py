"""Errors of the workbench application, and the one place that maps them to exit codes.

Every command is wrapped by :func:`guard`: an expected failure (bad input, a
missing file, an unknown name) prints one line ``error: ...`` on stderr and
exits with the code below, never with a traceback.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import TypeVar

import typer

from freepath.errors import FreepathError

F = TypeVar("F", bound=Callable[..., object])


class WorkbenchError(Exception):
    """Base class of the application's errors; the message is shown to the user."""

    exit_code = 1


class UsageError(WorkbenchError):
    """An option's value is malformed (e.g. a size that is not ROWSxCOLS)."""

    exit_code = 2

    def __init__(self, option: str, expected: str, received: object) -> None:
        self.option = option
        self.expected = expected
        self.received = received
        super().__init__(f"{option}: expected {expected}, got {received!r}")


EXIT_CODES: tuple[tuple[type[BaseException], int], ...] = (
    (WorkbenchError, 1),  # refined by the subclass's own exit_code
    (FreepathError, 3),  # input data or parameters the algorithms reject
    (OSError, 4),  # files and devices
)


def exit_code_for(error: BaseException) -> int | None:
    """Exit code for an expected error, or None for a bug (which keeps its traceback)."""
    if isinstance(error, WorkbenchError):
        return error.exit_code
    for kind, code in EXIT_CODES:
        if isinstance(error, kind):
            return code
    return None


def message_for(error: BaseException) -> str:
    if isinstance(error, OSError) and error.filename is not None:
        return f"{error.strerror or error}: {error.filename}"
    return str(error)


def guard(command: F) -> F:
    """Wrap a Typer command so that expected errors end in one clear message."""

    @functools.wraps(command)
    def run(*args, **kwargs):
        try:
            return command(*args, **kwargs)
        except KeyboardInterrupt:
            typer.echo("interrupted", err=True)
            raise typer.Exit(130) from None
        except Exception as error:  # noqa: BLE001 - sorted into expected and not below
            code = exit_code_for(error)
            if code is None:
                raise
            typer.echo(f"error: {message_for(error)}", err=True)
            raise typer.Exit(code) from None

    return run  # type: ignore[return-value]
