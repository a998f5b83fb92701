"""Parsing of option values shared by several commands."""

from __future__ import annotations

import re

from freepath import get_method, method_names

from .errors import UsageError


def parse_size(text: str, *, option: str = "--size") -> tuple[int, int]:
    """``"640x480"`` (columns x rows, as cameras state it) to ``(rows, cols)``."""
    match = re.fullmatch(r"\s*(\d+)\s*[xX]\s*(\d+)\s*", text)
    if not match or int(match[1]) == 0 or int(match[2]) == 0:
        raise UsageError(option, "COLSxROWS in pixels, e.g. 640x480", text)
    return int(match[2]), int(match[1])


def parse_methods(text: str, *, option: str = "--methods") -> tuple[str, ...]:
    """``"fuzzy,linear"`` to registered method names; unknown names list the known ones."""
    names = tuple(part.strip() for part in text.split(",") if part.strip())
    if not names:
        raise UsageError(option, f"a comma-separated list of {', '.join(method_names())}", text)
    for name in names:
        get_method(name)  # raises UnknownMethodError naming the known detectors
    if len(set(names)) != len(names):
        raise UsageError(option, "each method once", text)
    return names
