"""Files shared by the stores and commands: atomic writes, the output checks, bounded JSON input."""

from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

from .errors import WorkbenchError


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


def store_folder_of(path: str | os.PathLike[str]) -> Path | None:
    """The annotation store folder that `path` is in (or is), or None."""
    here = Path(os.path.realpath(path))
    for folder in (here, *here.parents):
        if any((folder / marker).is_file() for marker in STORE_MARKERS):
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
    from .errors import UsageError

    path = Path(path)
    if suffixes is not None and not folder and not any(path.name.lower().endswith(s) for s in suffixes):
        raise UsageError(option, f"a file name ending in {' or '.join(suffixes)}", str(path))
    for given in inputs:
        if given is not None and Path(given).exists() and path.exists() and _same_file(path, Path(given)):
            raise OutputIsInputError(f"{option} {path} is also an input of this command ({given}); "
                                     "choose another output, nothing was written")
    store = store_folder_of(path) if path.exists() or path.parent.exists() else None
    if store is None and not path.exists():
        parent = next((p for p in path.parents if p.exists()), None)
        store = None if parent is None else store_folder_of(parent)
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
        or nesting deeper than :func:`workbench.limits.max_json_depth`.
    workbench.limits.LimitExceededError
        Nesting deeper than the limit.
    """
    from .limits import LimitExceededError, max_json_depth

    if isinstance(data, (bytes, bytearray, memoryview)):
        try:
            data = bytes(data).decode("utf-8")
        except UnicodeDecodeError:
            raise JsonInputError(f"{source}: not UTF-8 text; expected {expected}") from None
    limit = max_json_depth()
    depth = _nesting_depth(data)
    if depth > limit:
        raise LimitExceededError(f"{source}: JSON nested {depth} levels deep", depth, limit, unit="levels",
                                 variable="WORKBENCH_MAX_JSON_DEPTH")
    try:
        return json.loads(data)
    except json.JSONDecodeError as error:
        raise JsonInputError(
            f"{source}: not valid JSON ({error.msg} at line {error.lineno}, column {error.colno}); expected {expected}"
        ) from None
    except (ValueError, RecursionError) as error:  # an integer of > 4300 digits; nesting past Python's stack
        raise JsonInputError(f"{source}: JSON that cannot be read ({error}); expected {expected}") from None


def _nesting_depth(text: str) -> int:
    """The deepest nesting of ``[`` and ``{`` outside strings, counted without parsing (vectorised)."""
    raw = np.frombuffer(text.encode("utf-8", "surrogatepass"), np.uint8)
    if raw.size == 0:
        return 0
    # A quote is escaped when an odd run of backslashes stands before it.
    backslash = raw == ord("\\")
    run = _run_lengths_before(backslash)
    quote = (raw == ord('"')) & (run % 2 == 0)
    inside = (np.cumsum(quote) % 2 == 1) & ~quote  # between an opening quote and its closing one
    opening = ((raw == ord("[")) | (raw == ord("{"))) & ~inside
    closing = ((raw == ord("]")) | (raw == ord("}"))) & ~inside
    level = np.cumsum(opening.astype(np.int64) - closing.astype(np.int64))
    return int(level.max(initial=0))


def _run_lengths_before(flags: np.ndarray) -> np.ndarray:
    """For each position, how many consecutive True flags end just before it."""
    index = np.arange(flags.size)
    last_false = np.maximum.accumulate(np.where(~flags, index, -1))
    ending = np.empty(flags.size, np.int64)
    ending[0] = 0
    ending[1:] = np.where(flags[:-1], index[:-1] - last_false[:-1], 0)
    return ending
