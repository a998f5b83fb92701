"""Files shared by the stores and commands: atomic writes, the output checks, bounded JSON input."""

from __future__ import annotations

import json
import os
import re
import sys
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

from workbench.errors import WorkbenchError


def write_atomic(path: Path, data: bytes) -> None:
    """Write `data` to `path` so that readers see the old file or the whole new one, never a part.

    The bytes go to a temporary file beside `path`, are fsynced and renamed
    over it with ``os.replace``; on any failure the temporary file is removed.
    """
    fd, temp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        os.fchmod(fd, 0o666 & ~_umask())  # mkstemp makes 0600; a new file should get the usual mode
        with os.fdopen(fd, "wb") as file:
            file.write(data)
            file.flush()
            os.fsync(file.fileno())
        os.replace(temp, path)
    except BaseException:
        Path(temp).unlink(missing_ok=True)
        raise


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


# --------------------------------------------------------------------------
# Output checks: the one rule for every file a command writes
# --------------------------------------------------------------------------

#: Files that mark a folder as a session's annotation store (the index, and the manifest of version-1 stores).
STORE_MARKERS = ("index.sqlite3", "manifest.json")


class OutputError(WorkbenchError):
    """An output that cannot be written as asked: it exists, it is an input, or it lies inside the annotation store."""

    exit_code = 4


class OutputExistsError(OutputError):
    """The output exists and --overwrite was not given."""

    def __init__(self, path: str | os.PathLike[str], *, option: str | None = None) -> None:
        self.path = Path(path)
        named = f"{option} " if option else ""
        super().__init__(f"{named}{path} exists; pass --overwrite to replace it")


class OutputIsInputError(OutputError):
    """The output would replace one of the command's inputs, or a file of the annotation store."""


def _same_file(a: Path, b: Path) -> bool:
    try:
        return os.path.samefile(a, b)
    except OSError:
        return os.path.realpath(a) == os.path.realpath(b)


def _is_store_folder(folder: Path) -> bool:
    """A store's index, or a version-1 store: its manifest beside the lock it always left."""
    index, manifest = (folder / marker for marker in STORE_MARKERS)
    return index.is_file() or (manifest.is_file() and (folder / ".lock").exists())


def store_folder_of(path: str | os.PathLike[str]) -> Path | None:
    """The annotation store folder that `path` is in (or is), or None."""
    here = Path(os.path.realpath(path))
    for folder in (here, *here.parents):
        if _is_store_folder(folder):
            return folder
    return None


def check_output(
    path: str | os.PathLike[str],
    *,
    overwrite: bool,
    option: str = "-o/--output",
    suffixes: tuple[str, ...] | None = None,
    inputs: tuple[str | os.PathLike[str] | None, ...] = (),
    folder: bool = False,
) -> Path:
    """Check, before any work, that a command may write `path`; make its missing parent folder.

    Parameters
    ----------
    path : path-like
        The output file (or, with `folder`, the output folder).
    overwrite : bool
        Whether an existing file may be replaced (``--overwrite``).
    option : str
        The option that names the output, for messages.
    suffixes : tuple of str, optional
        The file name endings the command writes, e.g. ``(".json",)``; another is refused.
    inputs : tuple of path-like
        The command's inputs (sessions, mask files, the annotation root's
        files): an output that is one of them is refused even with `overwrite`.
    folder : bool
        `path` is a folder of outputs (its files are checked by the caller).

    Returns
    -------
    Path

    Raises
    ------
    UsageError
        A suffix the option does not write.
    OutputExistsError
        The file exists and `overwrite` is False.
    OutputIsInputError
        `path` is an input of the command, or lies inside an annotation store.
    OutputError
        `path` is a folder (or, with `folder`, a file), or its folder cannot be made.
    """
    from workbench.errors import UsageError

    path = Path(path)
    if suffixes is not None and not folder and not any(path.name.lower().endswith(s) for s in suffixes):
        raise UsageError(option, f"a file name ending in {' or '.join(suffixes)}", str(path))
    for given in inputs:
        if given is not None and Path(given).exists() and path.exists() and _same_file(path, Path(given)):
            raise OutputIsInputError(f"{option} {path} is also an input of this command ({given}); "
                                     "choose another output, nothing was written")
    store = store_folder_of(path)  # walks up from the resolved path, so a file not yet there is checked too
    if store is not None:
        raise OutputIsInputError(f"{option} {path} lies inside the annotation store {store}, whose files only "
                                 "the store writes; choose another output, nothing was written")
    if folder:
        if path.exists() and not path.is_dir():
            raise OutputError(f"{option} {path}: not a folder")
    elif path.is_dir():
        raise OutputError(f"{option}: cannot write {path}: it is a folder")
    elif path.exists() and not overwrite:
        raise OutputExistsError(path, option=option)
    try:
        (path if folder else path.parent).mkdir(parents=True, exist_ok=True)
    except OSError as error:
        raise OutputError(f"{option}: cannot write {path}: its folder cannot be made ({error.strerror or error})") from None
    return path


# --------------------------------------------------------------------------
# JSON input: one reader, bounded
# --------------------------------------------------------------------------


class JsonInputError(WorkbenchError):
    """A JSON input that cannot be read: not UTF-8, not JSON, nested too deep, an integer too long."""

    exit_code = 3


def parse_json(data: bytes | str, *, source: str, expected: str) -> Any:
    """Decode a JSON document from outside, bounded in nesting depth.

    Parameters
    ----------
    data : bytes or str
        The document.
    source : str
        Where it came from (a path, an option), for messages.
    expected : str
        What the document should be, for messages (e.g. ``"a COCO JSON file"``).

    Raises
    ------
    JsonInputError
        Not UTF-8, not JSON, an integer of more digits than Python reads,
        or nesting deeper than :func:`workbench.store.limits.max_json_depth`.
    workbench.store.limits.LimitExceededError
        Nesting deeper than the limit.
    """
    from workbench.store.limits import LimitExceededError, max_json_depth

    if isinstance(data, (bytes, bytearray, memoryview)):
        try:
            data = bytes(data).decode("utf-8")
        except UnicodeDecodeError:
            raise JsonInputError(f"{source}: not UTF-8 text; expected {expected}") from None
    limit = max_json_depth()
    depth = _nesting_depth(data)
    if depth > limit:
        raise LimitExceededError(f"{source}: JSON nesting depth", depth, limit, unit="levels",
                                 variable="WORKBENCH_MAX_JSON_DEPTH")
    try:
        return json.loads(data)
    except json.JSONDecodeError as error:
        raise JsonInputError(
            f"{source}: not valid JSON ({error.msg} at line {error.lineno}, column {error.colno}); expected {expected}"
        ) from None
    except ValueError as error:  # an integer of more digits than Python converts (4300 by default)
        digits = sys.get_int_max_str_digits()
        what = f"an integer of more than {digits} digits" if "digits" in str(error) else str(error)
        raise JsonInputError(f"{source}: JSON that cannot be read ({what}); expected {expected}") from None
    except RecursionError:  # nesting past Python's stack, with a raised depth limit
        raise JsonInputError(f"{source}: JSON nested too deep for Python to read; expected {expected}") from None


#: Bytes of a JSON document scanned at once by :func:`_scan_json` (its temporary arrays then take ~15 MB).
_SCAN_CHUNK = 1 << 20


def _nesting_depth(text: str, *, chunk: int = _SCAN_CHUNK) -> int:
    """The deepest nesting of ``[`` and ``{`` outside strings, counted without parsing (vectorised)."""
    return _scan_json(text, chunk=chunk)[0]


def json_array_count(text: str, *, depth: int, chunk: int = _SCAN_CHUNK) -> int:
    """How many arrays (``[`` outside strings) open at nesting `depth` of a JSON text, counted without parsing.

    Parameters
    ----------
    text : str
        The JSON text (checked by nothing else: of malformed text the count is of its brackets).
    depth : int
        1 for the top-level value, 2 for the values in it, ...; e.g. the
        points ``[x, y]`` of a strokes file (a list of objects holding a
        list of points) are the arrays at depth 4.
    chunk : int
        Bytes scanned at once.

    Returns
    -------
    int
    """
    return _scan_json(text, count_at=depth, chunk=chunk)[1]


def _scan_json(text: str, *, count_at: int | None = None, chunk: int = _SCAN_CHUNK) -> tuple[int, int]:
    """``(deepest nesting, arrays opened at depth count_at)`` of a JSON text, outside strings.

    Escape sequences (a backslash and the character after it) are dropped
    first, so that every quote left opens or closes a string. The bytes are
    then scanned in chunks of `chunk` (no temporary array larger than a few
    times `chunk`), each carrying on the previous one's nesting level and
    whether it ended inside a string.
    """
    if "\\" in text:
        text = _ESCAPE.sub("", text)
    raw = np.frombuffer(text.encode("utf-8", "surrogatepass"), np.uint8)
    chunk = max(1, int(chunk))
    deepest = level = arrays = inside = 0
    for start in range(0, raw.size, chunk):
        kinds = np.take(_KINDS, raw[start:start + chunk])
        kinds = kinds[np.flatnonzero(kinds)]  # the quotes and brackets, in order
        if kinds.size == 0:
            continue
        # 1 from an opening quote up to (not including) its closing one
        within = (np.cumsum(kinds == _QUOTE, dtype=np.uint8) & 1) ^ inside
        inside = int(within[-1])
        steps = np.take(_STEPS, kinds)
        steps[within.view(bool)] = 0
        levels = np.cumsum(steps, dtype=np.int64)
        deepest = max(deepest, level + int(levels.max()))
        if count_at is not None:
            arrays += int(np.count_nonzero((kinds == _ARRAY) & (steps == 1) & (levels == count_at - level)))
        level += int(levels[-1])
    return deepest, arrays


_ESCAPE = re.compile(r"\\.", re.DOTALL)
# The scan's kind of each byte (0: neither a bracket nor a quote), and the step of the nesting level of each kind.
_ARRAY, _OBJECT, _CLOSE, _QUOTE = 1, 2, 3, 4
_KINDS = np.zeros(256, np.uint8)
_KINDS[[ord("["), ord("{"), ord("]"), ord("}"), ord('"')]] = [_ARRAY, _OBJECT, _CLOSE, _CLOSE, _QUOTE]
_STEPS = np.array([0, 1, 1, -1, 0], np.int8)
