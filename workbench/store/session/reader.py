"""Reading sessions: :class:`SessionReader`, complete files through their chunk index, files cut short by a scan.

A complete file's summary indexes its chunks; each chunk's message index
records (written after it) locate its messages, so the headers of its first
and last image give the range of frame indices it holds without reading an
image. :meth:`SessionReader.frames` then reads only the chunks that can hold
the frames asked for, and :meth:`SessionReader.frame_times` lists every frame
from those indexes alone. A file cut short (no summary) is walked record by
record from its start, every whole chunk checked by its CRC, up to the first
record that is cut or damaged (``docs/format.md``, "Reading").
"""

from __future__ import annotations

import bisect
import hashlib
import io
import itertools
import os
import struct
import zlib
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from google.protobuf.message import DecodeError
from mcap import records as mcap_records
from mcap.data_stream import ReadDataStream
from mcap.exceptions import McapError
from mcap.opcode import Opcode
from mcap.stream_reader import breakup_chunk

from freepath.errors import InvalidParameterError
from freepath.stereo import StereoCalibration

from workbench.store import locations
from workbench.store.calibration_file import CalibrationMismatchError, calibration_from_yaml, read_calibration
from workbench.store.session.records import (
    _CONTENT_ID_PREFIX, _FOOTER_LENGTH, _MAGIC, _NOT_A_SESSION, CALIBRATION_ATTACHMENT, LEFT_IMAGE_TOPIC,
    RIGHT_IMAGE_TOPIC, SESSION_METADATA, SESSION_START_METADATA, SOURCES_METADATA, EncodedImage, FrameTime,
    ImageFormat, NoCalibrationError, NotASessionError, SessionFormatError, SessionInfo, StereoFrame, _is_count,
)

class _Damaged(Exception):
    """A record cannot be read: the file ends inside it, or its content is corrupt."""


def _read_records(file, start: int, end: int, *, wanted=None) -> Iterator[tuple[int, int, bytes | None]]:
    """``(offset, opcode, body)`` of the records in ``[start, end)``.

    Bodies of opcodes for which ``wanted(opcode)`` is false are skipped, not
    read (body None). Raises :class:`_Damaged` where a record runs past `end`
    (a file cut short): no length is trusted beyond what the file holds.
    """
    offset = start
    while offset < end:
        file.seek(offset)
        prefix = file.read(9)
        if len(prefix) < 9:
            raise _Damaged(f"a record header at byte {offset} is cut")
        opcode, length = struct.unpack("<BQ", prefix)
        if offset + 9 + length > end:
            raise _Damaged(f"the record at byte {offset} runs past byte {end}")
        body = None
        if wanted is None or wanted(opcode):
            body = file.read(length)
            if len(body) < length:
                raise _Damaged(f"the record at byte {offset} is cut")
        yield offset, opcode, body
        offset += 9 + length


_RECORD_TYPES = {
    Opcode.CHANNEL: mcap_records.Channel,
    Opcode.CHUNK: mcap_records.Chunk,
    Opcode.CHUNK_INDEX: mcap_records.ChunkIndex,
    Opcode.METADATA: mcap_records.Metadata,
    Opcode.METADATA_INDEX: mcap_records.MetadataIndex,
    Opcode.ATTACHMENT: mcap_records.Attachment,
    Opcode.ATTACHMENT_INDEX: mcap_records.AttachmentIndex,
    Opcode.STATISTICS: mcap_records.Statistics,
    Opcode.FOOTER: mcap_records.Footer,
}


def _parse(opcode: int, body: bytes):
    """The mcap record of a body, or None for record types not used here."""
    kind = _RECORD_TYPES.get(opcode)
    if kind is None:
        return None
    try:
        return kind.read(ReadDataStream(io.BytesIO(body)))
    except (McapError, struct.error, UnicodeDecodeError, ValueError) as error:
        raise _Damaged(f"a {kind.__name__} record is corrupt ({error})") from None


def _attachment_intact(body: bytes) -> bool:
    """The attachment's CRC (over the record but the CRC itself) matches, or is not set."""
    (crc,) = struct.unpack("<I", body[-4:])
    return crc == 0 or crc == zlib.crc32(body[:-4])


def _chunk_records(chunk: mcap_records.Chunk) -> list:
    try:
        return breakup_chunk(chunk, validate_crc=True)
    except Exception as error:  # noqa: BLE001 - zstd/lz4, CRC and parse errors all mean a damaged chunk
        raise _Damaged(f"its content is corrupt ({type(error).__name__}: {error})") from None


@dataclass
class _Summary:
    """What the summary section (or, for a file cut short, its head) says."""

    channels: dict[int, str] = field(default_factory=dict)  # channel id -> topic
    chunk_indexes: list = field(default_factory=list)
    metadata: list = field(default_factory=list)  # mcap Metadata records in file order
    attachments: list = field(default_factory=list)  # mcap Attachment records
    damaged_attachments: int = 0  # attachments whose CRC does not match (left out of `attachments`)
    summary_start: int | None = None  # where the summary section starts: the end of the data section
    metadata_offsets: list = field(default_factory=list)  # where the metadata indexes put metadata records


@dataclass(frozen=True)
class _Skipped:
    """A damaged chunk that a walk with ``skip_damaged`` went around."""

    offset: int  # byte offset of the chunk record
    problem: str
    after_index: int | None  # the last frame yielded before it; None if none was


_DAMAGED = "<damaged chunk>"  # the topic of the items by which _stream reports a skipped chunk
_IMAGE_TOPICS = (LEFT_IMAGE_TOPIC, RIGHT_IMAGE_TOPIC)
_NO_FRAMES = "<no frames>"  # the span of a chunk whose message indexes list no image
_MESSAGE_HEAD = struct.Struct("<BQHIQ")  # a message record's opcode, length, channel id, sequence, log time
_INDEX_HEAD = struct.Struct("<BQHI")  # a message index record's opcode, length, channel id, entries' length
_CHUNK_HEAD_LENGTH = 9 + 8 + 8 + 8 + 4 + 4 + 8  # opcode, length, times, sizes, CRC, "" compression, records' length
_NO_INDEX = 2**32  # above every frame index (an MCAP sequence is a uint32)


@dataclass(frozen=True)
class _IndexedChunk:
    """A chunk of a complete file as its summary's chunk index gives it, and the frames it holds."""

    section: int  # its place in SessionReader._sections()
    index: mcap_records.ChunkIndex
    # (first, last) frame index of its images, from its message indexes and the
    # headers of those two messages; _NO_FRAMES; None where that cannot be told
    # without reading the chunk (no message indexes, a compressed chunk, an
    # index that does not match the messages)
    span: tuple[int, int] | str | None


class _Pairing:
    """Left and right images paired by frame index, in file order, as every read pairs them."""

    def __init__(self) -> None:
        self._pending: dict[int, dict[str, object]] = {}

    def add(self, topic: str, index: int, item: object) -> tuple[object, object] | None:
        """Note one image; the (left, right) pair once both halves of `index` are in."""
        sides = self._pending.setdefault(index, {})
        sides[topic] = item
        if len(sides) < 2:
            return None
        for older in [i for i in self._pending if i <= index]:
            del self._pending[older]  # a lone half of an older pair never completes
        return sides[LEFT_IMAGE_TOPIC], sides[RIGHT_IMAGE_TOPIC]


def _read_at(file, offset: int, size: int) -> bytes:
    file.seek(offset)
    return file.read(size)


def _records_start(chunk: mcap_records.ChunkIndex) -> int | None:
    """File offset of an uncompressed chunk's records; None for a compressed or inconsistent index entry."""
    if chunk.compression or chunk.compressed_size != chunk.uncompressed_size:
        return None
    if chunk.chunk_length != _CHUNK_HEAD_LENGTH + chunk.compressed_size:
        return None
    return chunk.chunk_start_offset + _CHUNK_HEAD_LENGTH


def _index_entries(file, chunk: mcap_records.ChunkIndex, channels: dict[int, str]) -> list[tuple[int, int, int]] | None:
    """``(offset in the chunk's records, channel id, log time)`` of each image message a chunk's message indexes list.

    One read of the message index records that follow the chunk. None where
    they are missing or do not parse, or where an image channel's index is
    not where the chunk index puts it.
    """
    offsets = chunk.message_index_offsets
    if not offsets or chunk.message_index_length <= 0:
        return None
    first = min(offsets.values())
    raw = _read_at(file, first, chunk.message_index_length)
    if len(raw) < chunk.message_index_length:
        return None
    entries, found, position = [], {}, 0
    while position < len(raw):
        if position + _INDEX_HEAD.size > len(raw):
            return None
        opcode, length, channel_id, entries_length = _INDEX_HEAD.unpack_from(raw, position)
        end = position + 9 + length
        if end > len(raw):
            return None
        if opcode == Opcode.MESSAGE_INDEX:
            if length < 6 or 6 + entries_length > length or entries_length % 16:
                return None
            found[first + position] = channel_id
            if channel_id in channels:
                body = position + _INDEX_HEAD.size
                pairs = struct.iter_unpack("<QQ", raw[body : body + entries_length])  # (log time, offset)
                entries.extend((offset, channel_id, time) for time, offset in pairs)
        position = end
    if any(found.get(offset) != channel_id for channel_id, offset in offsets.items() if channel_id in channels):
        return None
    return entries


def _peek_sequence(file, chunk: mcap_records.ChunkIndex, start: int, entry: tuple[int, int, int]) -> int | None:
    """The frame index (sequence) of the message an index entry points to, from its header alone.

    None unless the record there is a message of the entry's channel and log
    time that lies inside the chunk.
    """
    offset, channel_id, log_time = entry
    if offset + _MESSAGE_HEAD.size > chunk.uncompressed_size:
        return None
    raw = _read_at(file, start + offset, _MESSAGE_HEAD.size)
    if len(raw) < _MESSAGE_HEAD.size:
        return None
    opcode, length, channel, sequence, time = _MESSAGE_HEAD.unpack(raw)
    if opcode != Opcode.MESSAGE or channel != channel_id or time != log_time:
        return None
    if length < 2 + 4 + 8 + 8 or offset + 9 + length > chunk.uncompressed_size:  # channel, sequence, times
        return None
    return sequence


def _chunk_span(file, chunk: mcap_records.ChunkIndex, channels: dict[int, str]) -> tuple[int, int] | str | None:
    """The first and last frame index of a chunk's images (see :class:`_IndexedChunk`): two headers read."""
    start = _records_start(chunk)
    entries = _index_entries(file, chunk, channels) if start is not None else None
    if entries is None:
        return None
    if not entries:
        return _NO_FRAMES
    first = _peek_sequence(file, chunk, start, min(entries))
    last = _peek_sequence(file, chunk, start, max(entries))
    if first is None or last is None or first > last:
        return None
    return first, last


def _chunk_messages(
    file, chunk: mcap_records.ChunkIndex, channels: dict[int, str]
) -> list[tuple[str, int, int]] | None:
    """``(topic, frame index, log time)`` of a chunk's images in file order, from its message indexes and headers.

    The images themselves are not read; None where the indexes do not tell
    (see :func:`_index_entries`, :func:`_peek_sequence`).
    """
    start = _records_start(chunk)
    entries = _index_entries(file, chunk, channels) if start is not None else None
    if entries is None:
        return None
    out = []
    for entry in sorted(entries):
        sequence = _peek_sequence(file, chunk, start, entry)
        if sequence is None:
            return None
        out.append((channels[entry[1]], sequence, entry[2]))
    return out


class SessionReader:
    """Read a session, complete or cut short, lazily.

    Parameters
    ----------
    path : path-like or str
        The session file (also a ``.partial`` file of an unfinished recording),
        or its fsspec URL (``s3://bucket/walk.mcap``, :mod:`workbench.store.locations`):
        then every read is a ranged read, and a complete file's reads fetch
        only its footer, summary, chunk indexes and the chunks of the frames
        asked for.

    Attributes
    ----------
    path : Path or str
        A local file's Path; a URL's string.
    info : SessionInfo or None
        From the ``session`` metadata; for a file cut short before it, from
        ``session_start``, whose ``frame_count`` is 0 (use :attr:`frame_count`).
        None if the file has neither.
    calibration : StereoCalibration or None
        From the ``calibration.yml`` attachment; None if there is none.
    calibration_rms_px : float or None
    complete : bool
        The summary and footer are present and intact.
    session_id : str
        The session's identity (see :attr:`session_id`).

    Raises
    ------
    FileNotFoundError
        `path` does not exist.
    workbench.store.locations.LocationError
        `path` is a URL whose store cannot be reached, or refuses the credentials.
    NotASessionError
        An empty, non-MCAP or garbage file, or an MCAP file without both
        stereo image topics.
    SessionFormatError
        Malformed session metadata.
    workbench.store.calibration_file.CalibrationFileError
        A malformed calibration attachment.
    """

    def __init__(self, path: str | os.PathLike) -> None:
        self.path = locations.as_location(path)  # a Path for a local file, as callers expect
        self._remote = locations.is_url(self.path)
        self._count: int | None = None
        self._recovered: int | None = None
        self._session_id: str | None = None
        self._skipped: list[_Skipped] = []
        self._times: dict[int, FrameTime] | None = None
        self._chunk_list: list[_IndexedChunk] | None = None
        self._section_list: list[tuple[int, int, int | None]] | None = None
        with locations.open_input(self.path) as file:
            size = file.seek(0, io.SEEK_END)  # a URL's file knows its size: no request
            file.seek(0)
            if size == 0:
                raise NotASessionError(self.path, f"the file is empty; {_NOT_A_SESSION}")
            if file.read(len(_MAGIC)) != _MAGIC:
                raise NotASessionError(self.path, f"not an MCAP file; {_NOT_A_SESSION}")
            self._size = size
            summary = _read_summary(file, size)
            self.complete = summary is not None
            self._summary = summary if summary is not None else _read_head(file, size)
        self._check_topics()
        self.info = self._read_info()
        self.calibration, self.calibration_rms_px = self._read_calibration()

    def _open(self, *, buffering: int = -1):
        """The file again, for one read (a URL's size is known: no request to look it up)."""
        return locations.open_input(self.path, buffering=buffering, size=self._size)

    def _check_topics(self) -> None:
        topics = set(self._summary.channels.values())
        present = [t for t in (LEFT_IMAGE_TOPIC, RIGHT_IMAGE_TOPIC) if t in topics]
        if len(present) == 1:
            raise NotASessionError(self.path, f"it has only {present[0]}; {_NOT_A_SESSION}")
        if present:
            return
        names = {m.name for m in self._summary.metadata}
        if not self.complete and names & {SESSION_METADATA, SESSION_START_METADATA}:
            return  # a recording cut before its first chunk reached the disk: a session with no frames
        found = ", ".join(sorted(topics)) or "no topics"
        cut = "" if self.complete else f" (and it ends early, after {self._size} bytes)"
        raise NotASessionError(self.path, f"it has {found}{cut}; {_NOT_A_SESSION}")

    def _read_info(self) -> SessionInfo | None:
        by_name = {m.name: m.metadata for m in self._summary.metadata}  # the last record of each name wins
        metadata = by_name.get(SESSION_METADATA, by_name.get(SESSION_START_METADATA))
        if metadata is None:
            return None
        try:
            return SessionInfo.from_metadata(metadata)
        except SessionFormatError as error:
            raise SessionFormatError(f"{self.path}: {error}") from None

    def _read_calibration(self) -> tuple[StereoCalibration | None, float | None]:
        for attachment in self._summary.attachments:
            if attachment.name == CALIBRATION_ATTACHMENT:
                try:
                    text = attachment.data.decode("utf-8")
                except UnicodeDecodeError:
                    problem = f"the {CALIBRATION_ATTACHMENT} attachment is not text"
                    raise SessionFormatError(f"{self.path}: {problem}") from None
                loaded = calibration_from_yaml(text, source=f"{self.path}:{CALIBRATION_ATTACHMENT}")
                return loaded.calibration, loaded.rms_px
        return None, None

    @property
    def calibration_damaged(self) -> bool:
        """The file holds an attachment whose CRC does not match (the only one it writes is the calibration):
        :attr:`calibration` is then None because it could not be trusted, not because there was none."""
        return self.calibration is None and self._summary.damaged_attachments > 0

    # -- counts ------------------------------------------------------------------

    @property
    def frame_count(self) -> int:
        """Stereo frames: from the metadata of a complete file, else counted (once).

        A complete file without final metadata is counted from its chunks'
        message indexes (:meth:`frame_times`), a file cut short by a scan.
        """
        final = any(m.name == SESSION_METADATA for m in self._summary.metadata)
        if self.complete and self.info is not None and final:
            return self.info.frame_count
        if self._count is None:
            if self.complete and self._indexed_chunks():
                self._count = len(self.frame_times())
            else:
                self._count = sum(1 for _ in self._pairs(start=0, stop=None))
        return self._count

    @property
    def recovered_frames(self) -> int | None:
        """For a file cut short, the complete frames it holds (counted once); None for a complete file."""
        if self.complete:
            return None
        if self._recovered is None:
            self._recovered = self.frame_count
        return self._recovered

    @property
    def session_id(self) -> str:
        """The session's identity: the same for a session and every :func:`recover` of it (computed once).

        The ``session_id`` of its metadata (``session``, else ``session_start``)
        when it has one, as every session the workbench writes has. A file
        written before ids has a fingerprint of what recovery keeps:
        ``"content-"`` and the first 32 hex digits of the SHA-256 of the line
        ``"workbench-session-content-v1 {rows}x{cols} {index} {left_time_ns}
        {right_time_ns} {left_bytes} {right_bytes}\\n"`` (the image shape of
        the metadata, ``unknown`` without it; the first complete frame's index,
        capture times and stored image sizes), followed by that frame's left
        and right stored image bytes. Only that first frame is read (damaged
        chunks before it are skipped).

        Raises
        ------
        SessionFormatError
            The file has no ``session_id`` and no frame to derive one from.
        """
        if self._session_id is None:
            if self.info is not None and self.info.session_id is not None:
                self._session_id = self.info.session_id
            else:
                self._session_id = self._content_id()
        return self._session_id

    def _content_id(self) -> str:
        frames = self._frames(start=0, stop=None, decode=False, skipped=[])
        try:
            first = next(frames, None)
        finally:
            frames.close()
        if first is None:
            raise SessionFormatError(
                f"{self.path}: the session has no frames and no session id, so it has no identity; "
                "expected a session_id in its metadata or at least one complete frame"
            )
        shape = "x".join(map(str, self.info.image_shape)) if self.info is not None else "unknown"
        left, right = first.left.data, first.right.data
        line = f"workbench-session-content-v1 {shape} {first.index} {first.left_time_ns} {first.right_time_ns}"
        digest = hashlib.sha256(f"{line} {len(left)} {len(right)}\n".encode("ascii"))
        digest.update(left)
        digest.update(right)
        return _CONTENT_ID_PREFIX + digest.hexdigest()[:32]

    @property
    def damaged_chunks(self) -> tuple[int, ...]:
        """Byte offsets of the damaged chunks the latest ``frames(skip_damaged=True)`` went around so far."""
        return tuple(skipped.offset for skipped in self._skipped)

    # -- frame times ---------------------------------------------------------------

    def frame_times(self, *, skip_damaged: bool = False) -> dict[int, FrameTime]:
        """Every stereo pair's index and capture times, in index order, without reading an image.

        A complete file gives them from its chunks' message indexes and the
        headers of the messages they point to: a few bytes per image, read
        once per reader (the result is kept). A chunk whose indexes do not
        tell (none written, a compressed chunk, an index that does not match
        its messages) is read whole instead; a file cut short is scanned
        (:meth:`frames` without decoding).

        Parameters
        ----------
        skip_damaged : bool
            Leave out the frames of damaged chunks instead of raising (as
            :meth:`frames`). Only chunks that are read whole are checked: the
            message indexes of a complete file are trusted, and an image
            damaged inside an intact index is found by the :meth:`frames`
            that reads it.

        Returns
        -------
        dict of int to FrameTime
            Frame index -> ``(left_time_ns, right_time_ns)``; only pairs with
            both images, as :meth:`frames` yields them.

        Raises
        ------
        SessionFormatError
            A chunk that has to be read whole is damaged (not with `skip_damaged`).
        """
        if self._times is not None:
            return dict(self._times)
        chunks = self._indexed_chunks()
        times: dict[int, FrameTime] = {}
        skipped = [] if skip_damaged else None
        if self.complete and chunks:
            pairing = _Pairing()
            for topic, index, time_ns in self._indexed_messages(chunks, skipped):
                pair = pairing.add(topic, index, time_ns)
                if pair is not None:
                    times[index] = FrameTime(*pair)
        else:
            for index, left, right, _ in self._pairs(start=0, stop=None, skipped=skipped):
                times[index] = FrameTime(left.log_time, right.log_time)
        times = dict(sorted(times.items()))
        if not skipped:
            self._times = times
        return dict(times)

    def frame_indices(self, *, skip_damaged: bool = False) -> tuple[int, ...]:
        """The index of every stereo pair, increasing (:meth:`frame_times`' keys)."""
        return tuple(self.frame_times(skip_damaged=skip_damaged))

    def _indexed_messages(self, chunks: list[_IndexedChunk], skipped: list | None) -> Iterator[tuple[str, int, int]]:
        """``(topic, frame index, log time)`` of every image of a complete file, in file order."""
        channels = self._image_channels()
        sections = self._sections()
        with self._open(buffering=0) as file:
            for chunk in chunks:
                if chunk.span == _NO_FRAMES:
                    continue
                # over a URL a header peek is a request of its own (one per image): the chunk read whole is cheaper
                found = None if self._remote else _chunk_messages(file, chunk.index, channels)
                if found is not None:
                    yield from found
                    continue
                # the indexes do not tell: the chunk itself, read and checked as frames() reads it
                walk = self._stream([sections[chunk.section]], skip_damaged=skipped is not None)
                for topic, message, offset, _ in walk:
                    if topic == _DAMAGED:
                        skipped.append(_Skipped(offset=offset, problem=message, after_index=None))
                    elif message is not None:
                        yield topic, message.sequence, message.log_time

    def _image_channels(self) -> dict[int, str]:
        return {id_: topic for id_, topic in self._summary.channels.items() if topic in _IMAGE_TOPICS}

    # -- frames ------------------------------------------------------------------

    def frames(
        self,
        *,
        start: int = 0,
        stop: int | None = None,
        indices: Iterable[int] | None = None,
        decode: bool = True,
        skip_damaged: bool = False,
    ) -> Iterator[StereoFrame]:
        """The stereo pairs with ``start <= index < stop`` (and in `indices`), in index order, read lazily.

        A complete file is read through its chunk index: only the chunks
        that can hold the frames asked for are read (each whole, its CRC
        checked), found from the summary's chunk index and the first and last
        frame index of each chunk (two message headers, located by the
        chunk's message indexes). A file cut short is scanned from its start.

        Parameters
        ----------
        start, stop : int
            Range of frame indices (the MCAP ``sequence``); `stop` None = to the end.
        indices : iterable of int, optional
            Only these frame indices (any order, repeats ignored), read in one
            pass that touches only their chunks; with `start` and `stop`, the
            indices in that range. Indices the session lacks are not yielded
            (:meth:`frame_times` lists those it has).
        decode : bool
            Decode the images to arrays; False gives the stored bytes as
            :class:`EncodedImage`. Only the frames yielded are decoded.
        skip_damaged : bool
            Go around damaged chunks (a failed CRC, content that does not
            parse) instead of raising (a complete file) or ending (a file cut
            short): the walk goes on with the next record, or, where the
            record framing itself is broken in a complete file, at the next
            chunk of the summary's chunk index. The offsets of the chunks
            skipped are in :attr:`damaged_chunks`. A chunk that is not read
            (outside the frames asked for) is not checked.

        Yields
        ------
        StereoFrame
            Only pairs with both images: a pair cut in half at the end of a
            file cut short is left out.

        Raises
        ------
        SessionFormatError
            A chunk read from a complete file is damaged (the message names
            its byte offset and ``workbench recover``; not with
            `skip_damaged`), or an image cannot be decoded.
        """
        if not (_is_count(start) and start >= 0):
            raise InvalidParameterError("start", "a frame index >= 0", start)
        if stop is not None and not (_is_count(stop) and stop >= 0):
            raise InvalidParameterError("stop", "a frame index >= 0 or None", stop)
        wanted = None
        if indices is not None:
            try:
                values = None if isinstance(indices, (str, bytes)) else list(indices)
            except TypeError:
                values = None
            if values is None or not all(_is_count(i) and i >= 0 for i in values):
                raise InvalidParameterError("indices", "an iterable of frame indices >= 0 or None", indices)
            wanted = tuple(sorted({int(i) for i in values}))
        skipped = None
        if skip_damaged:
            skipped = self._skipped = []
        yield from self._frames(start=start, stop=stop, wanted=wanted, decode=decode, skipped=skipped)

    def _frames(
        self, *, start: int, stop: int | None, decode: bool, skipped: list | None, wanted: tuple[int, ...] | None = None
    ) -> Iterator[StereoFrame]:
        """:meth:`frames`; with `skipped` a list, damaged chunks are gone around and noted in it."""
        count = 0
        for index, left, right, name in self._pairs(start=start, stop=stop, wanted=wanted, skipped=skipped):
            count += 1
            yield StereoFrame(
                index=index,
                left_time_ns=left.log_time,
                right_time_ns=right.log_time,
                left=self._image(left, index, "left", decode),
                right=self._image(right, index, "right", decode),
                source_name=name,
            )
        if start == 0 and stop is None and wanted is None and self._count is None and skipped is None:
            self._count = count

    def _image(self, message, index: int, side: str, decode: bool) -> np.ndarray | EncodedImage:
        try:
            image = CompressedImage.FromString(message.data)
            encoded = EncodedImage(image.data, ImageFormat(image.format))
        except (DecodeError, ValueError) as error:
            raise SessionFormatError(f"{self.path}: the {side} image of frame {index} is malformed ({error})") from None
        if not decode:
            return encoded
        array = cv2.imdecode(np.frombuffer(encoded.data, np.uint8), cv2.IMREAD_UNCHANGED)
        if array is None:
            problem = f"the {side} image of frame {index} cannot be decoded as {encoded.format.value}"
            raise SessionFormatError(f"{self.path}: {problem}")
        return array

    def _pairs(
        self, *, start: int, stop: int | None, wanted: tuple[int, ...] | None = None, skipped: list | None = None
    ) -> Iterator[tuple[int, object, object, str | None]]:
        """``(index, left message, right message, source name)`` of every complete pair asked for.

        `wanted` (increasing, or None for all) narrows ``[start, stop)``.
        With `skipped` a list, damaged chunks are gone around and noted in it
        (as :class:`_Skipped`, with the index of the last pair yielded before).
        """
        if wanted is not None:
            if not wanted:
                return
            start, stop = max(start, wanted[0]), wanted[-1] + 1 if stop is None else min(stop, wanted[-1] + 1)
            chosen = frozenset(wanted)
        pairing = _Pairing()
        names: dict[int, str] = {}
        last = None
        sections = self._plan(start=start, stop=stop, wanted=wanted)
        for channel_topic, message, offset, sources in self._stream(sections, skip_damaged=skipped is not None):
            if channel_topic == _DAMAGED:
                skipped.append(_Skipped(offset=offset, problem=message, after_index=last))
                continue
            names.update(sources)
            if message is None:
                continue
            index = message.sequence
            if index < start:
                continue
            if stop is not None and index >= stop:
                return  # frames are written in increasing index order
            pair = pairing.add(channel_topic, index, message)
            if pair is not None and (wanted is None or index in chosen):
                last = index
                yield index, pair[0], pair[1], names.pop(index, None)

    # -- the chunk index -------------------------------------------------------------

    def _indexed_chunks(self) -> list[_IndexedChunk]:
        """The chunks of a complete file that its summary indexes, in file order, with their frame spans (once).

        Empty for a file cut short. Per chunk: one read of its message index
        records and of two message headers, no image.
        """
        if self._chunk_list is None:
            chunks: list[_IndexedChunk] = []
            if self.complete:
                channels = self._image_channels()
                at = {start: i for i, (start, _, kind) in enumerate(self._sections()) if kind == Opcode.CHUNK}
                with self._open(buffering=0) as file:
                    for index in sorted(self._summary.chunk_indexes, key=lambda c: c.chunk_start_offset):
                        section = at.pop(index.chunk_start_offset, None)  # once per chunk
                        if section is not None:
                            chunks.append(_IndexedChunk(section, index, _chunk_span(file, index, channels)))
            self._chunk_list = chunks
        return self._chunk_list

    def _plan(
        self, *, start: int, stop: int | None, wanted: tuple[int, ...] | None
    ) -> list[tuple[int, int, int | None]]:
        """The sections of the data section to walk for the frames asked for (see :meth:`_sections`).

        A file cut short, and a read of every frame, walk them all. Otherwise
        each chunk that can hold a frame asked for is walked, with the
        sections between it and the chunk before (the ``sources`` metadata
        that names its frames, and the file's head before the first chunk).
        A chunk whose span is not known from its indexes is walked if a frame
        asked for lies between the spans of the known chunks around it.
        """
        sections = self._sections()
        chunks = self._indexed_chunks()
        if not chunks or (start == 0 and stop is None and wanted is None):
            return sections
        last = _NO_INDEX - 1 if stop is None else stop - 1

        def asked(first: int, final: int) -> bool:
            """Is a frame asked for in [first, final]?"""
            first, final = max(first, start), min(final, last)
            if first > final:
                return False
            if wanted is None:
                return True
            at = bisect.bisect_left(wanted, first)
            return at < len(wanted) and wanted[at] <= final

        spans = [c.span if isinstance(c.span, tuple) else None for c in chunks]
        before, after = [0] * len(chunks), [_NO_INDEX] * len(chunks)  # the known spans around each chunk
        for position in range(1, len(chunks)):
            previous = spans[position - 1]
            before[position] = previous[1] if previous is not None else before[position - 1]
        for position in range(len(chunks) - 2, -1, -1):
            following = spans[position + 1]
            after[position] = following[0] if following is not None else after[position + 1]
        chosen, previous_section = [], -1
        for position, chunk in enumerate(chunks):
            if chunk.span == _NO_FRAMES:
                needed = False
            elif spans[position] is not None:
                needed = asked(*spans[position])
            else:
                needed = asked(before[position], after[position])
            if needed:
                chosen.extend(sections[previous_section + 1 : chunk.section + 1])
            previous_section = chunk.section
        return chosen

    def _stream(
        self, sections: list[tuple[int, int, int | None]], *, skip_damaged: bool = False
    ) -> Iterator[tuple[str | None, object, int, dict[int, str]]]:
        """``(topic, image message or None, offset, new source names)`` through `sections` of the data section.

        Reads chunk by chunk; a file cut short ends at its first incomplete
        or damaged record, a damaged record of a complete file raises
        :class:`SessionFormatError`. With `skip_damaged` a damaged chunk
        gives ``(_DAMAGED, problem, its offset, {})`` instead, and the walk
        goes on with the next record; in a complete file, where the framing
        is broken, with the next section: the next chunk or metadata record
        that the summary indexes (:meth:`_sections`).
        """
        topics = dict(self._summary.channels)
        wanted = lambda opcode: opcode in (Opcode.METADATA, Opcode.CHUNK)  # noqa: E731 - indexes are skipped
        with self._open() as file:
            for start, end, expected in sections:
                indexed = expected == Opcode.CHUNK
                chunk_read = False
                try:
                    for offset, opcode, body in _read_records(file, start, end, wanted=wanted):
                        if expected is not None and offset == start and opcode != expected:
                            what = "a chunk's" if indexed else "a metadata record's"
                            raise _Damaged(f"its record has opcode {opcode:#04x}, not {what}")
                        if opcode == Opcode.DATA_END or opcode == Opcode.FOOTER:
                            break
                        if opcode not in (Opcode.METADATA, Opcode.CHUNK):
                            continue
                        kind = "chunk" if opcode == Opcode.CHUNK else "metadata record"
                        try:
                            record = _parse(opcode, body)
                            records = _chunk_records(record) if opcode == Opcode.CHUNK else []
                        except _Damaged as damage:
                            problem = f"the {kind} at byte {offset}: {damage}"
                            if skip_damaged:
                                if opcode == Opcode.CHUNK:
                                    yield _DAMAGED, problem, offset, {}
                                continue  # a damaged record whose framing holds: on with the next one
                            if self.complete:
                                raise self._damaged_error(problem) from None
                            return  # the end of a file cut short
                        if opcode == Opcode.METADATA:
                            if record.name == SOURCES_METADATA:
                                yield None, None, offset, _source_names(record.metadata)
                            continue
                        chunk_read = True
                        for record in records:
                            if isinstance(record, mcap_records.Channel):
                                topics[record.id] = record.topic
                            elif isinstance(record, mcap_records.Message):
                                topic = topics.get(record.channel_id)
                                if topic in _IMAGE_TOPICS:
                                    yield topic, record, offset, {}
                except _Damaged as damage:  # the record framing is broken
                    if not self.complete:
                        return  # the end of a file cut short
                    problem = f"the {'chunk' if indexed else 'record'} at byte {start}: {damage}"
                    if not skip_damaged:
                        raise self._damaged_error(problem) from None
                    if indexed and not chunk_read:
                        yield _DAMAGED, problem, start, {}
                    # else the damage lies outside a chunk (its message indexes, metadata): no frame is lost

    def _damaged_error(self, problem: str) -> SessionFormatError:
        return SessionFormatError(
            f"{self.path} is damaged: {problem}; `workbench recover {self.path} -o FIXED.mcap` "
            "rewrites every other frame into a complete file"
        )

    def _sections(self) -> list[tuple[int, int, int | None]]:
        """The spans of the data section, walked one by one: ``(start, end, opcode indexed at start or None)``.

        A complete file is cut where its summary indexes a chunk or a
        metadata record, so that a record whose framing is broken costs only
        its own span; a file cut short is one span, to its end. Computed once.
        """
        if self._section_list is not None:
            return self._section_list
        if not self.complete or self._summary.summary_start is None:
            self._section_list = [(len(_MAGIC), self._size, None)]
            return self._section_list
        end = self._summary.summary_start
        starts = {c.chunk_start_offset: Opcode.CHUNK for c in self._summary.chunk_indexes}
        starts.update({offset: Opcode.METADATA for offset in self._summary.metadata_offsets if offset not in starts})
        bounds = [len(_MAGIC), *sorted(o for o in starts if len(_MAGIC) < o < end), end]
        pairs = enumerate(itertools.pairwise(bounds))
        self._section_list = [(a, b, starts.get(a) if i else None) for i, (a, b) in pairs]
        return self._section_list

    def close(self) -> None:
        """Nothing stays open between calls; kept for the context manager."""

    def __enter__(self) -> SessionReader:
        return self

    def __exit__(self, *exc_info) -> bool:
        self.close()
        return False


def _source_names(metadata: dict[str, str]) -> dict[int, str]:
    out = {}
    for key, value in metadata.items():
        try:
            out[int(key)] = value
        except ValueError:
            continue  # not a frame index: ignored
    return out


def _read_summary(file, size: int) -> _Summary | None:
    """The summary section of a complete file; None if the footer or summary is missing or damaged."""
    if size < 2 * len(_MAGIC) + _FOOTER_LENGTH:
        return None
    file.seek(size - len(_MAGIC))
    if file.read(len(_MAGIC)) != _MAGIC:
        return None
    footer_offset = size - len(_MAGIC) - _FOOTER_LENGTH
    file.seek(footer_offset)
    raw = file.read(_FOOTER_LENGTH)
    opcode, length, summary_start, _, crc = struct.unpack("<BQQQI", raw)
    if opcode != Opcode.FOOTER or length != _FOOTER_LENGTH - 9 or not (len(_MAGIC) <= summary_start <= footer_offset):
        return None
    if summary_start == 0:
        return None  # no summary: the file is not one the writer finished
    file.seek(summary_start)
    covered = file.read(footer_offset + _FOOTER_LENGTH - 4 - summary_start)  # summary and footer up to its CRC
    if crc != 0 and zlib.crc32(covered) != crc:
        return None
    summary = _Summary(summary_start=summary_start)
    try:
        for _, opcode, body in _read_records(file, summary_start, footer_offset):
            record = _parse(opcode, body)
            if isinstance(record, mcap_records.Channel):
                summary.channels[record.id] = record.topic
            elif isinstance(record, mcap_records.ChunkIndex):
                summary.chunk_indexes.append(record)
            elif isinstance(record, (mcap_records.MetadataIndex, mcap_records.AttachmentIndex)):
                if isinstance(record, mcap_records.MetadataIndex):
                    summary.metadata_offsets.append(record.offset)
                _read_indexed(file, record, summary, size)
    except _Damaged:
        return None
    return summary


def _read_indexed(file, index, summary: _Summary, size: int) -> None:
    """Read the metadata or attachment record an index points to into `summary`."""
    for offset, opcode, body in _read_records(file, index.offset, min(size, index.offset + index.length)):
        if isinstance(index, mcap_records.MetadataIndex) and opcode == Opcode.METADATA:
            summary.metadata.append(_parse(opcode, body))
        elif opcode == Opcode.ATTACHMENT:
            if _attachment_intact(body):
                summary.attachments.append(_parse(opcode, body))
            else:
                summary.damaged_attachments += 1
        return


def _read_head(file, size: int) -> _Summary:
    """For a file cut short: its attachments and metadata, and the channels of its first chunk.

    Only the bodies of those records and of the first chunk are read; the
    other chunks are skipped by their lengths.
    """
    head = _Summary()
    first_chunk = [True]
    def wanted(opcode: int) -> bool:
        return opcode in (Opcode.METADATA, Opcode.ATTACHMENT) or (opcode == Opcode.CHUNK and first_chunk[0])

    try:
        for _, opcode, body in _read_records(file, len(_MAGIC), size, wanted=wanted):
            if opcode == Opcode.METADATA:
                head.metadata.append(_parse(opcode, body))
            elif opcode == Opcode.ATTACHMENT:
                if _attachment_intact(body):
                    head.attachments.append(_parse(opcode, body))
                else:
                    head.damaged_attachments += 1
            elif opcode == Opcode.CHUNK and body is not None:
                first_chunk[0] = False
                for record in _chunk_records(_parse(opcode, body)):
                    if isinstance(record, mcap_records.Channel):
                        head.channels[record.id] = record.topic
            elif opcode in (Opcode.DATA_END, Opcode.FOOTER):
                break
    except _Damaged:
        pass  # the end of the file
    return head


def session_calibration(reader: SessionReader, path: Path | None) -> StereoCalibration:
    """The calibration file given, else the session's; it must be for the session's image size."""
    if path is not None:
        calib, source = read_calibration(path).calibration, str(path)
    elif reader.calibration is not None:
        calib, source = reader.calibration, f"the calibration of {reader.path}"
    elif reader.calibration_damaged:
        raise NoCalibrationError(
            f"the calibration attachment of {reader.path} is damaged (its CRC does not match), so it is not used; "
            "pass the rig's calibration with --calibration FILE (an OpenCV YAML file, e.g. from `workbench calibrate`)"
        )
    else:
        raise NoCalibrationError(
            f"{reader.path} has no stereo calibration; pass one with --calibration FILE "
            "(an OpenCV YAML file, e.g. from `workbench calibrate`)"
        )
    if reader.info is not None and calib.image_shape != reader.info.image_shape:
        (rows, cols), (s_rows, s_cols) = calib.image_shape, reader.info.image_shape
        raise CalibrationMismatchError(f"{source} is for {cols}x{rows} images; the session's are {s_cols}x{s_rows}")
    return calib
