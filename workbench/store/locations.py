"""Where data lives: a local path or an fsspec URL (``s3://bucket/key``), and the one place that tells them apart.

Sessions, annotation roots and the outputs of ``compare``, ``tune`` and
``detect`` may be local paths (every worker of a cluster must then see the
same disk) or URLs of an object store. A *location* is a :class:`~pathlib.Path`
for a local path and the URL string for a URL (:func:`as_location`); every
function here takes either.

Reading a URL
    :func:`open_input` gives a seekable binary file whose reads are ranged
    GETs, each extended by :data:`READ_BLOCK_BYTES` (see there why) and the
    last few kept (fsspec's ``readahead`` cache, remembering
    :data:`READ_RANGES_KEPT` ranges instead of one), so a session reader
    fetches only the chunks of the frames it is asked for.
Writing a URL
    An object store has no rename, so the local rule (temporary file, fsync,
    rename; :func:`workbench.store.files.write_atomic`) cannot be followed.
    Instead every output goes in one request: :func:`write_bytes` is one PUT
    (``fs.pipe_file``) and :func:`upload_file` one PUT of a file written
    locally. S3 makes an object visible only once its PUT has completed (and
    a multipart upload, which s3fs uses above 100 MB, only once it is
    completed), so a reader sees the old object or the whole new one, never
    a part; a failed write leaves the old object.
Annotation stores
    are SQLite files, which need a local disk: :func:`local_snapshot` copies
    a (small, bounded) store folder into a temporary folder for reading.

Configuration
    Nothing here adds options of its own. s3fs (through botocore) reads the
    standard AWS configuration: ``AWS_ACCESS_KEY_ID``,
    ``AWS_SECRET_ACCESS_KEY``, ``AWS_SESSION_TOKEN``, ``AWS_PROFILE`` and
    ``~/.aws/config``/``credentials``, ``AWS_DEFAULT_REGION``,
    ``AWS_MAX_ATTEMPTS`` (retries of a failed request) and
    ``AWS_ENDPOINT_URL`` (another S3-compatible server). fsspec's own
    configuration applies too: ``FSSPEC_S3_<ARGUMENT>`` variables and
    ``FSSPEC_S3`` (a JSON object of s3fs arguments), or the JSON files of
    ``~/.config/fsspec/``. To use MinIO, Ceph or another S3-compatible store::

        export AWS_ENDPOINT_URL=http://minio.example:9000
        export AWS_ACCESS_KEY_ID=... AWS_SECRET_ACCESS_KEY=...

    (or ``FSSPEC_S3_ENDPOINT_URL=http://minio.example:9000``). Every worker
    process of a cluster needs the same variables in its environment. Other
    schemes work where their fsspec implementation is installed (``gs://``
    with gcsfs, ``az://`` with adlfs, ``memory://`` built in).

Errors
    A missing object raises :class:`FileNotFoundError` carrying the URL (as a
    missing local file does); a store that cannot be reached, refused
    credentials, or a scheme without an installed implementation raise
    :class:`LocationError`, one line naming the location and the fix.
"""

from __future__ import annotations

import contextlib
import errno
import functools
import os
import re
import shutil
import tempfile
import urllib.parse
from collections.abc import Iterator
from pathlib import Path, PurePosixPath
from typing import IO, Any

from workbench.errors import UsageError, WorkbenchError
from workbench.store.files import (
    STORE_MARKERS,
    OutputError,
    OutputExistsError,
    OutputIsInputError,
    _umask,
    check_output,
    write_atomic,
)
from workbench.store.limits import LimitExceededError, _Limit

__all__ = [
    "MAX_SNAPSHOT_FILES",
    "MAX_SNAPSHOT_MB",
    "READ_BLOCK_BYTES",
    "READ_RANGES_KEPT",
    "STORE_SEARCH_DEPTH",
    "Location",
    "LocationError",
    "as_location",
    "check_output_location",
    "exists",
    "input_size",
    "is_url",
    "join",
    "local_snapshot",
    "max_snapshot_bytes",
    "max_snapshot_files",
    "name",
    "open_input",
    "stem",
    "upload_file",
    "write_bytes",
]

#: A local path, or the string of an fsspec URL.
Location = str | Path

#: Bytes a URL's file fetches beyond each read that misses its cache (:func:`_recent_ranges`).
#: A session read is scattered small reads (the footer, the summary, per chunk its message index and
#: two message headers) and whole-chunk reads (megabytes, one GET each however small the block).
#: Each small read far from the others costs one request whatever the block, so a larger block
#: mostly fetches bytes nobody reads: 64 KiB keeps the index reads of a session of 5 MB chunks to
#: about 4 % of its bytes, and still holds a summary section or a run of ``sources`` metadata in
#: one fetch. (s3fs's default, 50 MB, would fetch most of a session on its first read.)
READ_BLOCK_BYTES = 64 * 1024

#: Fetched ranges a URL's file keeps (:func:`_recent_ranges`).
READ_RANGES_KEPT = 4

#: Default bounds on the folder :func:`local_snapshot` copies (raised with the environment variables below).
MAX_SNAPSHOT_FILES = 50_000
MAX_SNAPSHOT_MB = 2048
_SNAPSHOT_FILES = _Limit("WORKBENCH_MAX_SNAPSHOT_FILES", MAX_SNAPSHOT_FILES)
_SNAPSHOT_MB = _Limit("WORKBENCH_MAX_SNAPSHOT_MB", MAX_SNAPSHOT_MB, integer=False)

#: Folders above an output URL that are checked for being an annotation store (a store's files are
#: directly in ``ROOT/<stem>/``, so 3 covers them with a margin; each level costs one or two requests).
STORE_SEARCH_DEPTH = 3

_SCHEME = re.compile(r"^([A-Za-z][A-Za-z0-9+.\-]+)(?:::[A-Za-z][A-Za-z0-9+.\-]*)*://")
_CREDENTIALS_HINT = (
    "expected a store that answers, with credentials: for s3:// the AWS_ACCESS_KEY_ID and AWS_SECRET_ACCESS_KEY "
    "variables (or a profile in ~/.aws), and AWS_ENDPOINT_URL for a server other than AWS (MinIO, moto)"
)


class LocationError(WorkbenchError):
    """A URL that cannot be used: its store cannot be reached, refuses the credentials, or has no fsspec implementation.

    Attributes
    ----------
    location : str
    problem : str
    """

    exit_code = 4  # files and devices, as an OSError

    def __init__(self, location: object, problem: str, *, expected: str = _CREDENTIALS_HINT) -> None:
        self.location, self.problem = str(location), problem
        super().__init__(f"{location}: {problem}; {expected}")


# --------------------------------------------------------------------------
# Names
# --------------------------------------------------------------------------


def is_url(location: object) -> bool:
    """Whether `location` is a URL of a filesystem other than the local one.

    Parameters
    ----------
    location : str or path-like
        ``"scheme://..."`` (also fsspec's chained ``"simplecache::s3://..."``)
        is a URL unless the scheme is ``file``; a plain path, a ``file://``
        URL and every :class:`os.PathLike` are not.

    Returns
    -------
    bool
    """
    if not isinstance(location, str):
        return False
    match = _SCHEME.match(location)
    return match is not None and match.group(1).lower() not in ("file", "local")


def as_location(text: str | os.PathLike[str]) -> Location:
    """The location `text` names: the URL string for a URL, else a :class:`Path` (``file://`` URLs too).

    Parameters
    ----------
    text : str or path-like

    Returns
    -------
    str or Path

    Raises
    ------
    UsageError
        A URL with nothing after ``scheme://``.
    """
    if isinstance(text, os.PathLike):
        return Path(text)
    if is_url(text):
        if not text.split("://", 1)[1].strip("/"):
            raise UsageError("location", "a URL naming a bucket or folder after scheme://", text)
        return text
    if text.lower().startswith("file://"):
        return Path(urllib.parse.unquote(urllib.parse.urlsplit(text).path))
    return Path(text)


def join(location: str | os.PathLike[str], *parts: str) -> Location:
    """`location` with `parts` appended: ``/``-separated for a URL, :meth:`Path.joinpath` for a path.

    Parameters
    ----------
    location : str or path-like
    *parts : str
        Names or ``/``-separated relative paths; empty parts are skipped.

    Returns
    -------
    str or Path
    """
    location = as_location(location)
    if isinstance(location, Path):
        return location.joinpath(*parts)
    tail = "/".join(part.strip("/") for part in parts if part and part.strip("/"))
    return f"{location.rstrip('/')}/{tail}" if tail else location


def name(location: str | os.PathLike[str]) -> str:
    """The last component of `location` (a trailing ``/`` ignored): ``"walk.mcap"`` of ``s3://b/runs/walk.mcap``."""
    location = as_location(location)
    if isinstance(location, Path):
        return location.name
    return location.split("://", 1)[1].rstrip("/").rsplit("/", 1)[-1]


def stem(location: str | os.PathLike[str]) -> str:
    """:func:`name` without its last suffix, as :attr:`Path.stem` (``"walk"`` of ``.../walk.mcap``)."""
    return PurePosixPath(name(location)).stem


def _parent(url: str) -> str | None:
    """The folder URL above `url`, or None at the top (the bucket)."""
    scheme, rest = url.split("://", 1)
    rest = rest.rstrip("/")
    return f"{scheme}://{rest.rsplit('/', 1)[0]}" if "/" in rest else None


# --------------------------------------------------------------------------
# The filesystem of a URL, and its errors
# --------------------------------------------------------------------------


def _filesystem(url: str) -> tuple[Any, str]:
    """``(fsspec filesystem, path inside it)`` of a URL (fsspec keeps one filesystem per configuration)."""
    import fsspec

    try:
        return fsspec.core.url_to_fs(url)
    except (ImportError, ValueError) as error:
        if isinstance(error, ImportError) or "Protocol not known" in str(error):  # fsspec names what to install
            raise LocationError(url, f"no filesystem for its scheme ({_reason(error)})",
                                expected="expected a scheme whose fsspec implementation is installed (s3fs for s3://)"
                                ) from None
        raise LocationError(url, f"not a URL fsspec can use ({error})",
                            expected="expected scheme://bucket/key, e.g. s3://bucket/sessions/walk.mcap") from None


def _remote_errors() -> tuple[type[BaseException], ...]:
    """Exceptions meaning the store could not be asked: connection, timeout, credentials (botocore, aiohttp)."""
    kinds: list[type[BaseException]] = [ConnectionError, TimeoutError]
    with contextlib.suppress(ImportError):
        from botocore.exceptions import BotoCoreError

        kinds.append(BotoCoreError)
    with contextlib.suppress(ImportError):
        from aiohttp import ClientError

        kinds.append(ClientError)
    return tuple(kinds)


@contextlib.contextmanager
def _translated(url: str, action: str, *, missing: bool = True) -> Iterator[None]:
    """Turn what a store raises into one :class:`LocationError`, and (with `missing`) FileNotFoundError carrying `url`."""
    try:
        yield
    except (LocationError, OutputError, LimitExceededError, UsageError):
        raise
    except FileNotFoundError:
        if not missing:
            raise
        raise FileNotFoundError(errno.ENOENT, "No such file or object", url) from None
    except PermissionError as error:
        raise LocationError(url, f"cannot {action}: access denied ({_reason(error)})") from None
    except _remote_errors() as error:
        raise LocationError(url, f"cannot {action}: {_reason(error)}") from None
    except OSError as error:  # what s3fs makes of the store's other refusals
        raise LocationError(url, f"cannot {action}: {_reason(error)}",
                            expected="expected a location the store accepts") from None


def _reason(error: BaseException) -> str:
    text = str(error.strerror if isinstance(error, OSError) and error.strerror else error) or type(error).__name__
    return " ".join(text.split())  # one line


# --------------------------------------------------------------------------
# Reading
# --------------------------------------------------------------------------


@functools.cache
def _recent_ranges() -> type:
    """The cache class of a URL's file, registered with fsspec on first use (fsspec is imported only then)."""
    from fsspec.caching import BaseCache, register_cache

    class RecentRanges(BaseCache):
        """fsspec's ``readahead`` cache that keeps the last :data:`READ_RANGES_KEPT` ranges it fetched, not one.

        A miss fetches ``[start, end + blocksize)`` in one request (a large
        read is one GET, as with ``readahead``); a read that starts inside a
        kept range fetches only the rest. Keeping a few ranges matters to a
        session read, which alternates between places: the summary at the
        end and the metadata records it indexes, a chunk's message index and
        the next chunk's first header. Memory: at most the kept ranges.
        """

        name = "workbench-recent-ranges"

        def __init__(self, blocksize: int, fetcher, size: int, keep: int = READ_RANGES_KEPT) -> None:
            super().__init__(blocksize, fetcher, size)
            self.keep = max(1, int(keep))
            self.ranges: list[tuple[int, bytes]] = []  # (offset, bytes), the most recently used last

        def _fetch(self, start: int | None, end: int | None) -> bytes:
            start = 0 if start is None else start
            end = self.size if end is None else min(end, self.size)
            if start >= self.size or start >= end:
                return b""
            head, begin = b"", start
            for position, (offset, data) in enumerate(self.ranges):
                if offset <= start < offset + len(data):
                    self.ranges.append(self.ranges.pop(position))
                    if end <= offset + len(data):
                        self.hit_count += 1
                        return data[start - offset : end - offset]
                    head, begin = data[start - offset :], offset + len(data)  # fetch only the rest
                    break
            self.miss_count += 1
            stop = min(self.size, end + self.blocksize)
            data = self.fetcher(begin, stop)
            self.total_requested_bytes += stop - begin
            self.ranges.append((begin, data))
            del self.ranges[: -self.keep]
            return head + data[: end - begin]

    register_cache(RecentRanges, clobber=True)
    return RecentRanges


@contextlib.contextmanager
def open_input(location: str | os.PathLike[str], *, buffering: int = -1, size: int | None = None) -> Iterator[IO[bytes]]:
    """A seekable binary file of `location`, closed on leaving the context.

    Parameters
    ----------
    location : str or path-like
        A local path, or a URL (read by ranged GETs, each extended by
        :data:`READ_BLOCK_BYTES`, the last :data:`READ_RANGES_KEPT` kept).
    buffering : int
        For a local file, as :func:`open`'s (0: unbuffered); a URL's file
        has its own cache.
    size : int, optional
        The object's size in bytes when the caller knows it: a URL's file
        then skips the request that looks it up.

    Yields
    ------
    binary file
        With ``read``, ``seek`` and ``tell``.

    Raises
    ------
    FileNotFoundError
        The file or object does not exist (``filename`` is `location`).
    LocationError
        The store cannot be reached, or refuses the credentials (also during reads).
    """
    location = as_location(location)
    if isinstance(location, Path):
        with open(location, "rb", buffering=buffering) as file:
            yield file
        return
    with _translated(location, "read it"):
        fs, path = _filesystem(location)
        try:
            file = fs.open(path, "rb", block_size=READ_BLOCK_BYTES, cache_type=_recent_ranges().name, size=size)
        except IsADirectoryError:
            raise IsADirectoryError(errno.EISDIR, "Is a folder, not an object", location) from None
        except ValueError as error:  # s3fs: a bucket, not a key
            raise LocationError(location, f"not an object ({error})", expected="expected scheme://bucket/key") from None
    with _translated(location, "read it", missing=False), file:  # a FileNotFoundError of the caller's is its own
        yield file


def input_size(location: str | os.PathLike[str]) -> int:
    """Size of the file or object at `location`, bytes.

    Raises
    ------
    FileNotFoundError
    IsADirectoryError
        `location` is a folder (a prefix of objects).
    LocationError
    """
    location = as_location(location)
    if isinstance(location, Path):
        return location.stat().st_size
    with _translated(location, "read it"):
        fs, path = _filesystem(location)
        fs.invalidate_cache(path)
        info = fs.info(path)
    if info.get("type") == "directory":
        raise IsADirectoryError(errno.EISDIR, "Is a folder, not an object", location)
    return int(info["size"])


def exists(location: str | os.PathLike[str]) -> bool:
    """Whether a file, folder, object or prefix of objects exists at `location`.

    The filesystem's listing cache is dropped for `location` first: s3fs keeps
    the listings it has made, and would not see an object written since
    (by this process through another call, or by another process).

    Raises
    ------
    LocationError
    """
    location = as_location(location)
    if isinstance(location, Path):
        return location.exists()
    with _translated(location, "look it up"):
        fs, path = _filesystem(location)
        fs.invalidate_cache(path)
        return bool(fs.exists(path))


# --------------------------------------------------------------------------
# Writing
# --------------------------------------------------------------------------


def write_bytes(location: str | os.PathLike[str], data: bytes) -> None:
    """Write `data` to `location` whole or not at all.

    A local file is written by :func:`workbench.store.files.write_atomic`
    (temporary file, fsync, rename; its folder must exist). An object store
    has no rename: the object is written by one PUT (``fs.pipe_file``; a
    multipart upload above 100 MB), which S3 makes visible only once it is
    complete, so a reader sees the old object or the new one.

    Parameters
    ----------
    location : str or path-like
    data : bytes

    Raises
    ------
    OSError
        A local write failed.
    LocationError
        The store cannot be reached, refuses the credentials or the write.
    FileNotFoundError
        The URL's bucket does not exist.
    """
    location = as_location(location)
    if isinstance(location, Path):
        write_atomic(location, bytes(data))
        return
    with _translated(location, "write it"):
        fs, path = _filesystem(location)
        fs.pipe_file(path, bytes(data))
        fs.invalidate_cache(path)


def upload_file(local_path: str | os.PathLike[str], location: str | os.PathLike[str]) -> None:
    """Put a file written locally (an ``.rrd``, say) at `location`, whole or not at all.

    To a URL: one PUT of the file (``fs.put_file``; a multipart upload,
    aborted on failure, above 100 MB), visible only once complete. To a
    local path: copied to a temporary file beside it, fsynced and renamed.

    Raises
    ------
    FileNotFoundError
        `local_path` does not exist, or the URL's bucket does not.
    LocationError
    """
    source = Path(local_path)
    location = as_location(location)
    if not source.is_file():
        raise FileNotFoundError(errno.ENOENT, "No such file", str(source))
    if isinstance(location, Path):
        _copy_atomic(source, location)
        return
    with _translated(location, "write it"):
        fs, path = _filesystem(location)
        fs.put_file(str(source), path)
        fs.invalidate_cache(path)


def _copy_atomic(source: Path, target: Path) -> None:
    """Copy `source` to `target` as :func:`write_atomic` writes, without holding the file in memory."""
    fd, temp = tempfile.mkstemp(dir=target.parent, prefix=f".{target.name}.", suffix=".tmp")
    try:
        os.fchmod(fd, 0o666 & ~_umask())
        with os.fdopen(fd, "wb") as out, open(source, "rb") as into:
            shutil.copyfileobj(into, out, 1 << 20)
            out.flush()
            os.fsync(out.fileno())
        os.replace(temp, target)
    except BaseException:
        Path(temp).unlink(missing_ok=True)
        raise


# --------------------------------------------------------------------------
# The output checks
# --------------------------------------------------------------------------


def check_output_location(
    location: str | os.PathLike[str],
    *,
    overwrite: bool,
    option: str = "-o/--output",
    suffixes: tuple[str, ...] | None = None,
    inputs: tuple[str | os.PathLike[str] | None, ...] = (),
    folder: bool = False,
) -> Location:
    """Check, before any work, that a command may write `location` (:func:`workbench.store.files.check_output` for URLs).

    A local path is checked by :func:`~workbench.store.files.check_output`
    (which also makes its missing folder). A URL is checked by the same
    rules, in this order, with a few requests: its suffix; not one of the
    `inputs` (URLs compared after fsspec's normalisation), even with
    `overwrite`; not inside an annotation store (a folder up to
    :data:`STORE_SEARCH_DEPTH` levels above it holding ``index.sqlite3``, or
    a version-1 ``manifest.json`` beside its ``.lock``); its bucket exists;
    not a folder (a prefix of objects); not existing unless `overwrite`.
    An object store needs no folder made.

    Parameters
    ----------
    location : str or path-like
        The output file or object (with `folder`, the folder of outputs).
    overwrite : bool
        ``--overwrite``: an existing output may be replaced.
    option : str
        The option that names the output, for messages.
    suffixes : tuple of str, optional
        The endings the command writes, e.g. ``(".json",)``; another is refused.
    inputs : tuple of str or path-like
        The command's inputs, local or URLs; None entries are skipped.
    folder : bool
        `location` is a folder of outputs (its files are checked by the caller).

    Returns
    -------
    str or Path
        The location (:func:`as_location`).

    Raises
    ------
    UsageError
        A suffix the option does not write.
    OutputIsInputError
        `location` is an input, or lies inside an annotation store.
    OutputExistsError
        It exists and `overwrite` is False.
    OutputError
        It is a folder (or, with `folder`, an object), or its bucket does not exist.
    LocationError
        The store cannot be reached.
    """
    location = as_location(location)
    if isinstance(location, Path):
        local_inputs = tuple(given for given in inputs if given is not None and not is_url(given))
        return check_output(location, overwrite=overwrite, option=option, suffixes=suffixes, inputs=local_inputs,
                            folder=folder)
    if suffixes is not None and not folder and not any(name(location).lower().endswith(s) for s in suffixes):
        raise UsageError(option, f"a file name ending in {' or '.join(suffixes)}", location)
    for given in inputs:
        if given is not None and is_url(given) and _same_url(location, given):
            raise OutputIsInputError(f"{option} {location} is also an input of this command ({given}); "
                                     "choose another output, nothing was written")
    with _translated(location, "look it up"):
        fs, path = _filesystem(location)
        store = _store_folder_above(fs, location, include_self=folder)
        if store is not None:
            raise OutputIsInputError(f"{option} {location} lies inside the annotation store {store}, whose files "
                                     "only the store writes; choose another output, nothing was written")
        bucket = path.split("/", 1)[0]
        if hasattr(fs, "split_path") and not fs.exists(bucket):  # s3fs, gcsfs: a bucket must exist to be written
            raise OutputError(f"{option}: cannot write {location}: its bucket {bucket} does not exist")
        fs.invalidate_cache(path)
        try:
            kind = fs.info(path).get("type")
        except FileNotFoundError:
            kind = None
    if folder and kind == "file":
        raise OutputError(f"{option} {location}: not a folder")
    if not folder and kind == "directory":
        raise OutputError(f"{option}: cannot write {location}: it is a folder")
    if not folder and kind is not None and not overwrite:
        raise OutputExistsError(location, option=option)
    return location


def _same_url(a: str, b: str) -> bool:
    """Whether two URLs name the same object: the same filesystem class and path once fsspec strips the scheme."""
    (fs_a, path_a), (fs_b, path_b) = _filesystem(a), _filesystem(b)
    return type(fs_a) is type(fs_b) and path_a.rstrip("/") == path_b.rstrip("/")


def _store_folder_above(fs, url: str, *, include_self: bool) -> str | None:
    """The annotation store folder among the :data:`STORE_SEARCH_DEPTH` folders above `url` (and `url`), or None."""
    index, manifest = STORE_MARKERS
    folders = [url.rstrip("/")] if include_self else []
    here = _parent(url)
    while here is not None and len(folders) < STORE_SEARCH_DEPTH + include_self:
        folders.append(here)
        here = _parent(here)

    def there(folder: str, marker: str) -> bool:
        path = fs._strip_protocol(join(folder, marker))
        fs.invalidate_cache(path)
        return bool(fs.exists(path))

    for folder in folders:
        if there(folder, index) or (there(folder, manifest) and there(folder, ".lock")):
            return folder
    return None


# --------------------------------------------------------------------------
# Local copies of small remote folders
# --------------------------------------------------------------------------


def max_snapshot_files() -> int:
    """Files :func:`local_snapshot` copies at most (``WORKBENCH_MAX_SNAPSHOT_FILES``, default :data:`MAX_SNAPSHOT_FILES`)."""
    return int(_SNAPSHOT_FILES.value())


def max_snapshot_bytes() -> int:
    """Bytes :func:`local_snapshot` copies at most (``WORKBENCH_MAX_SNAPSHOT_MB``, default :data:`MAX_SNAPSHOT_MB`)."""
    return int(_SNAPSHOT_MB.value() * (1 << 20))


@contextlib.contextmanager
def local_snapshot(folder: str | os.PathLike[str]) -> Iterator[Path]:
    """A local copy of a folder, e.g. an annotation store ``s3://bucket/annotations/<stem>/``, removed afterwards.

    Parameters
    ----------
    folder : str or path-like
        A URL: every object under it is downloaded (concurrently) into
        ``<temporary folder>/<name(folder)>/``, keeping the relative keys,
        after its listing is checked against the limits. A local path is
        yielded as it is (nothing is copied).

    Yields
    ------
    Path
        The local folder; it does not exist when `folder` holds no object
        (a session without ground truth). Its parent is a fresh temporary
        folder, so ``(path.parent, path.name)`` serve as a store's root and stem.

    Raises
    ------
    LimitExceededError
        More than :func:`max_snapshot_files` objects or
        :func:`max_snapshot_bytes` bytes under `folder`.
    LocationError
        The store cannot be reached; `folder` is an object, not a folder;
        a key would land outside the copy (``..`` in it).
    """
    location = as_location(folder)
    if isinstance(location, Path):
        yield location
        return
    url = location.rstrip("/")
    with tempfile.TemporaryDirectory(prefix="workbench-snapshot-") as temp:
        target = Path(temp) / name(url)
        with _translated(url, "download it"):
            fs, path = _filesystem(url)
            fs.invalidate_cache(path)
            try:
                listing = fs.find(path, detail=True, withdirs=False)
            except FileNotFoundError:
                listing = {}
        pairs = _snapshot_plan(url, path.rstrip("/"), listing, target)
        if pairs:
            for local in {local.parent for _, local in pairs}:
                local.mkdir(parents=True, exist_ok=True)
            with _translated(url, "download it"):
                fs.get([remote for remote, _ in pairs], [str(local) for _, local in pairs])
        yield target


def _snapshot_plan(url: str, root: str, listing: dict, target: Path) -> list[tuple[str, Path]]:
    """``(remote path, local path)`` of each object of a listing under `root`, checked against the limits."""
    files = {key: info for key, info in listing.items() if info.get("type", "file") == "file" and not key.endswith("/")}
    count, total = len(files), sum(int(info.get("size") or 0) for info in files.values())
    if count > max_snapshot_files():
        raise LimitExceededError(f"{url}: objects in the folder to copy", count, max_snapshot_files(), unit="files",
                                 variable=_SNAPSHOT_FILES.variable)
    if total > max_snapshot_bytes():
        raise LimitExceededError(f"{url}: bytes in the folder to copy", f"{total / (1 << 20):.1f}",
                                 f"{max_snapshot_bytes() / (1 << 20):g}", unit="MB", variable=_SNAPSHOT_MB.variable)
    pairs = []
    for key in sorted(files):
        relative = key[len(root):].lstrip("/") if key.startswith(root + "/") else ""
        parts = relative.split("/")
        if not relative or any(part in ("", ".", "..") for part in parts):
            what = "is an object, not a folder" if key == root else f"holds the key {key!r}, which has no place in a copy"
            raise LocationError(url, what, expected="expected a folder of objects with plain relative names")
        pairs.append((key, target.joinpath(*parts)))
    return pairs
