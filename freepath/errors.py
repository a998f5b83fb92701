"""Errors and warnings raised by :mod:`freepath`.

Every error derives from :class:`FreepathError` and from :class:`ValueError`,
so callers can catch either. Each subclass carries the offending values as
attributes, and its message names the argument, what is allowed and what was
received.
"""

from __future__ import annotations

from collections.abc import Sequence


class FreepathError(ValueError):
    """Base class of every error raised by freepath."""


class InvalidInputError(FreepathError):
    """An input array has the wrong shape, dtype or content.

    Attributes
    ----------
    argument : str
        Name of the offending argument.
    expected : str
        What the argument must be.
    received : str
        What was passed.
    """

    def __init__(self, argument: str, expected: str, received: str) -> None:
        self.argument = argument
        self.expected = expected
        self.received = received
        super().__init__(f"{argument}: expected {expected}, got {received}")


class InvalidParameterError(FreepathError):
    """A parameter lies outside its allowed range.

    Attributes
    ----------
    name : str
        Name of the parameter.
    allowed : str
        The allowed range or set of values.
    value : object
        The value received.
    """

    def __init__(self, name: str, allowed: str, value: object) -> None:
        self.name = name
        self.allowed = allowed
        self.value = value
        super().__init__(f"{name}: must be {allowed}, got {value!r}")


class UnknownMethodError(FreepathError):
    """A detector name that is not registered.

    Attributes
    ----------
    name : str
        The name asked for.
    known : tuple of str
        The registered names.
    """

    def __init__(self, name: str, known: Sequence[str]) -> None:
        self.name = name
        self.known = tuple(known)
        super().__init__(
            f"method: unknown detector {name!r}; known detectors are {', '.join(self.known)}"
        )


class FreepathWarning(UserWarning):
    """A defined but degenerate result, e.g. a disparity map with no valid pixel."""
