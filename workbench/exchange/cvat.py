"""CVAT "Segmentation mask 1.1" zips: writing them, reading them, the label palettes and the checks of zip members.

A Pascal-VOC-like zip: ``labelmap.txt``, ``ImageSets/Segmentation/default.txt``,
``SegmentationClass/<name>.png`` (RGB, a colour per label, background black =
ignore) and ``SegmentationObject/<name>.png`` (one instance per label present,
in the Pascal VOC instance colours), the layout CVAT's exporter writes and its
importer (datumaro's ``voc`` format) reads. See ``docs/exchange.md``.
"""

from __future__ import annotations

import contextlib
import functools
import io
import re
import warnings
import zipfile
import zlib
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np
from PIL import Image, UnidentifiedImageError

try:  # zipfile reads LZMA members only where Python was built with it
    from lzma import LZMAError
except ImportError:  # pragma: no cover - a Python without lzma
    LZMAError = zlib.error

from workbench.exchange.common import ExchangeFormatError, ExportFrame, IncomingFrame, _index_from_name, _label_of, frame_name
from workbench.store.annotations import FREE, IGNORE, NOT_FREE
from workbench.store.limits import ZIP_RATIO_FLOOR_BYTES, LimitExceededError, check_image_bytes, max_pixels, max_zip_member_bytes, max_zip_ratio

# The store's palette colours, so CVAT shows the labels as the store's PNGs do.
COLORS_RGB = {IGNORE: (0, 0, 0), FREE: (0, 200, 0), NOT_FREE: (139, 0, 0)}

LABELMAP_FILE = "labelmap.txt"
SUBSETS_DIR = "ImageSets/Segmentation"
CLASS_DIR = "SegmentationClass"
OBJECT_DIR = "SegmentationObject"
LABELMAP_HEADER = "# label:color_rgb:parts:actions"

_UNKNOWN = 7  # a marker in decoded label arrays: a colour or index no label has


# --------------------------------------------------------------------------
# CVAT "Segmentation mask 1.1"
# --------------------------------------------------------------------------


def voc_instance_color(instance: int) -> tuple[int, int, int]:
    """Pascal VOC's colour of instance (or class) number `instance` (0 black, 1 (128, 0, 0), 2 (0, 128, 0), ...)."""
    rgb = [0, 0, 0]
    for bit in range(7, -1, -1):
        for channel in range(3):
            rgb[channel] |= ((instance >> channel) & 1) << bit
        instance >>= 3
    return tuple(rgb)


def cvat_archive(frames: Sequence[ExportFrame]) -> bytes:
    """The CVAT "Segmentation mask 1.1" zip of `frames`, as bytes.

    ``labelmap.txt`` names background (ignore), free and not_free with the
    store's colours; ``SegmentationClass/NNNNNN.png`` holds those colours (RGB);
    ``SegmentationObject/NNNNNN.png`` one instance per label present, in
    Pascal VOC instance colours (free first), background black.
    """
    buffer = io.BytesIO()
    with zipfile.ZipFile(buffer, "w", compression=zipfile.ZIP_DEFLATED) as archive:
        archive.writestr(LABELMAP_FILE, _labelmap_text())
        archive.writestr(f"{SUBSETS_DIR}/default.txt", "".join(f"{frame_name(f.index)}\n" for f in frames))
        class_lut = np.zeros((256, 3), np.uint8)
        for label, rgb in COLORS_RGB.items():
            class_lut[label] = rgb
        for frame in frames:
            name = frame_name(frame.index)
            archive.writestr(f"{CLASS_DIR}/{name}.png", _png_rgb(class_lut[frame.mask]))
            archive.writestr(f"{OBJECT_DIR}/{name}.png", _png_rgb(_instance_image(frame.mask)))
    return buffer.getvalue()


def _labelmap_text() -> str:
    lines = [LABELMAP_HEADER]
    for name, label in (("background", IGNORE), ("free", FREE), ("not_free", NOT_FREE)):
        lines.append(f"{name}:{','.join(map(str, COLORS_RGB[label]))}::")
    return "\n".join(lines) + "\n"


def _instance_image(mask: np.ndarray) -> np.ndarray:
    """RGB instance colours: instance 1, 2 for the labels present (free first), black for ignore."""
    lut = np.zeros((256, 3), np.uint8)
    present = [label for label in (FREE, NOT_FREE) if np.any(mask == label)]
    for instance, label in enumerate(present, start=1):
        lut[label] = voc_instance_color(instance)
    return lut[mask]


def _png_rgb(rgb: np.ndarray) -> bytes:
    buffer = io.BytesIO()
    Image.fromarray(np.ascontiguousarray(rgb), "RGB").save(buffer, format="PNG", compress_level=6)
    return buffer.getvalue()


@dataclass(frozen=True)
class CvatContents:
    """The frames of a CVAT zip, and the listed images it has no mask of (not annotated in CVAT)."""

    frames: tuple[IncomingFrame, ...]
    unannotated: tuple[str, ...]


def read_cvat(data: bytes, *, source: str = "the CVAT zip") -> CvatContents:
    """The frames of a CVAT "Segmentation mask 1.1" zip, structure checked now, masks decoded on demand.

    The images are those of ``ImageSets/Segmentation/*.txt`` (named
    ``NNNNNN``, the frame index, as ``--images`` writes them); each one's
    ``SegmentationClass/NNNNNN.png`` is mapped to labels by the colours of
    ``labelmap.txt`` (labels free, not_free, and background or ignore, any
    case). A listed image without a class mask was not annotated in CVAT and
    is left out. The zip may hold its dataset in one folder.

    Every member is checked before any is read: not encrypted, compressed
    by a method zipfile reads, and not inflating beyond
    :func:`workbench.store.limits.max_zip_member_bytes` (text members: 1/64 of it)
    or by more than :func:`workbench.store.limits.max_zip_ratio` to one; each is
    then read no further than the size its header declares.

    Raises
    ------
    ExchangeFormatError
        Not a zip, an encrypted member or one of an unknown compression
        method, a member that does not inflate to what its header says (bad
        CRC, broken deflate data), no labelmap.txt or image list, a malformed
        labelmap, an image name that is no frame index, a mask that is no
        PNG. Loading a frame raises it for a colour no label of ours has.
    workbench.store.limits.LimitExceededError
        A member larger or more compressed than the limits allow, a mask of
        more pixels than :func:`workbench.store.limits.max_pixels`.
    """
    try:
        archive = zipfile.ZipFile(io.BytesIO(data))
        members = {info.filename: info for info in archive.infolist() if not info.is_dir()}
    except (zipfile.BadZipFile, zipfile.LargeZipFile, OSError, ValueError, EOFError) as error:
        raise ExchangeFormatError(f'{source}: not a zip file ({error}); expected a CVAT "Segmentation mask 1.1" export') from None
    for info in members.values():
        _check_member(info, source)
    root = _dataset_root(members, source)
    labelmap_name = f"{root}{LABELMAP_FILE}"
    if labelmap_name not in members:
        raise ExchangeFormatError(
            f"{source}: no {labelmap_name}; it maps the mask colours to labels (CVAT's Segmentation mask 1.1 export has it)"
        )
    labelmap = _parse_labelmap(_read_member(archive, labelmap_name, source), f"{source}: {labelmap_name}")
    frames, unannotated, seen = [], [], {}
    for name in _image_names(archive, members, root, source):
        where = f"{source}: image {name!r} (in {root}{SUBSETS_DIR})"
        index = _index_from_name(name, where)
        if index is None:
            raise ExchangeFormatError(
                f"{where}: expected the frame index as 6 digits (e.g. 000042), as `workbench export --images` names "
                "the images to make the CVAT task from"
            )
        if index in seen:
            raise ExchangeFormatError(f"{source}: images {seen[index]!r} and {name!r} are both frame {index}")
        seen[index] = name
        member = f"{root}{CLASS_DIR}/{name}.png"
        if member not in members:
            unannotated.append(name)
            continue
        payload = _read_member(archive, member, source)
        check_image_bytes(payload, what=f"{source}: {member}")  # the header's size, before any pixel is decoded
        shape = _png_shape(payload, f"{source}: {member}")
        frames.append(IncomingFrame(index=index, where=f"{source}: {member}", shape=shape,
                                    load=_ClassMask(payload, f"{source}: {member}", labelmap)))
    return CvatContents(frames=tuple(frames), unannotated=tuple(unannotated))


def _dataset_root(members: Mapping[str, zipfile.ZipInfo], source: str) -> str:
    """The folder in the zip holding ImageSets/Segmentation (``""`` at the top)."""
    matches = (re.fullmatch(rf"(.*/)?{SUBSETS_DIR}/[^/]+\.txt", name) for name in members)
    roots = {match.group(1) or "" for match in matches if match}
    if not roots:
        raise ExchangeFormatError(
            f"{source}: no {SUBSETS_DIR}/default.txt (the list of images); expected a CVAT "
            '"Segmentation mask 1.1" zip with labelmap.txt, ImageSets/, SegmentationClass/ and SegmentationObject/'
        )
    if len(roots) > 1:
        raise ExchangeFormatError(f"{source}: holds several datasets (in {sorted(roots)}); expected one")
    return roots.pop()


#: Compression methods zipfile reads: stored, deflate, bzip2, LZMA (99, for one, is WinZip's AES encryption).
_ZIP_METHODS = {zipfile.ZIP_STORED: "stored", zipfile.ZIP_DEFLATED: "deflate", zipfile.ZIP_BZIP2: "bzip2",
                zipfile.ZIP_LZMA: "LZMA"}
#: Text members (labelmap.txt, the image lists) may inflate to this fraction of a member's limit (16 MiB of 1 GiB).
_TEXT_MEMBER_SHARE = 64


def _is_text_member(name: str) -> bool:
    return name.lower().endswith(".txt")


def _member_limit(name: str) -> int:
    """Bytes a member may inflate to: text members get 1/64 of :func:`max_zip_member_bytes`."""
    limit = max_zip_member_bytes()
    return limit // _TEXT_MEMBER_SHARE if _is_text_member(name) else limit


def _megabytes(size: int) -> str:
    """Bytes as MiB for a message: 1536, 16, 0.01."""
    mib = size / (1 << 20)
    return f"{mib:.0f}" if mib >= 100 else f"{mib:.3g}"


def _check_member(info: zipfile.ZipInfo, source: str) -> None:
    """Refuse, from its header alone, a member that is encrypted, of an unknown method, too large or too compressed."""
    name = info.filename
    if info.flag_bits & 0x1:
        raise ExchangeFormatError(f"{source}: {name} is encrypted; expected an unencrypted CVAT export zip")
    if info.compress_type not in _ZIP_METHODS:
        aes = " (WinZip AES encryption)" if info.compress_type == 99 else ""
        raise ExchangeFormatError(
            f"{source}: {name} is compressed by method {info.compress_type}{aes}, which cannot be read; "
            f"expected one of {', '.join(_ZIP_METHODS.values())} (CVAT writes deflate)"
        )
    limit = _member_limit(name)
    if info.file_size > limit:
        share = f" (a text member: 1/{_TEXT_MEMBER_SHARE} of the limit of a zip member)" if _is_text_member(name) else ""
        raise LimitExceededError(
            f"{source}: {name}'s uncompressed size{share}", _megabytes(info.file_size),
            _megabytes(limit), unit="MiB", variable="WORKBENCH_MAX_ZIP_MEMBER_MB",
        )
    ratio_limit = max_zip_ratio()
    if info.file_size > ZIP_RATIO_FLOOR_BYTES and info.file_size > ratio_limit * max(info.compress_size, 1):
        ratio = info.file_size / max(info.compress_size, 1)
        raise LimitExceededError(
            f"{source}: {name} inflates from {info.compress_size} to {info.file_size} bytes, a compression ratio",
            f"{ratio:.0f}", f"{ratio_limit:g}", unit="to 1", variable="WORKBENCH_MAX_ZIP_RATIO",
        )


def _read_member(archive: zipfile.ZipFile, name: str, source: str) -> bytes:
    """A member's bytes, read no further than its header's size (checked by :func:`_check_member`)."""
    info = archive.getinfo(name)
    _check_member(info, source)
    try:
        with archive.open(info) as member:
            data = member.read(info.file_size + 1)  # zipfile stops at the declared size; this is the bound
    except (zipfile.BadZipFile, zlib.error, LZMAError, OSError, ValueError, EOFError, NotImplementedError,
            RuntimeError) as error:  # bad CRC-32, broken deflate data, an unknown method, a password needed
        raise ExchangeFormatError(f"{source}: {name} cannot be read from the zip ({error})") from None
    if len(data) != info.file_size:
        raise ExchangeFormatError(
            f"{source}: {name} inflates to {len(data)}{'+' if len(data) > info.file_size else ''} bytes, "
            f"not the {info.file_size} its header declares"
        )
    return data


def _image_names(archive: zipfile.ZipFile, members, root: str, source: str) -> list[str]:
    """The names of ``ImageSets/Segmentation/*.txt`` (every subset), in order, each once."""
    names: dict[str, None] = {}
    for member in sorted(m for m in members if re.fullmatch(rf"{re.escape(root)}{SUBSETS_DIR}/[^/]+\.txt", m)):
        try:
            text = _read_member(archive, member, source).decode("utf-8")
        except UnicodeDecodeError:
            raise ExchangeFormatError(f"{source}: {member} is not UTF-8 text; expected image names, one a line") from None
        names.update((line.strip(), None) for line in text.splitlines() if line.strip())
    return list(names)


@dataclass(frozen=True)
class _Labelmap:
    """``labelmap.txt``: each colour's label name and our label (None for another label), and the file's label order."""

    colors: Mapping[tuple[int, int, int], tuple[str, int | None]]
    order: tuple[int | None, ...]  # our label of each line, for grey masks of label numbers

    @functools.cached_property
    def color_lut(self) -> np.ndarray:
        """(2**24,) uint8: the label of every 24-bit colour ``r << 16 | g << 8 | b``, _UNKNOWN for most.

        16 MB, made once per zip: a lookup of the pixels, no sort of them.
        """
        lut = np.full(1 << 24, _UNKNOWN, np.uint8)
        for (r, g, b), (_, label) in self.colors.items():
            lut[(r << 16) | (g << 8) | b] = _UNKNOWN if label is None else label
        return lut


def _parse_labelmap(data: bytes, where: str) -> _Labelmap:
    """Lines ``name:r,g,b:parts:actions``; ``#`` comments and blank lines skipped."""
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError:
        raise ExchangeFormatError(f"{where}: not UTF-8 text") from None
    colors: dict[tuple[int, int, int], tuple[str, int | None]] = {}
    names: list[str] = []  # in labelmap order: grey class masks number the labels so
    seen: set[str] = set()  # the duplicate test, in constant time (a labelmap may have many lines)
    for number, line in enumerate(text.splitlines(), start=1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        fields = line.split(":")
        if len(fields) != 4:
            raise ExchangeFormatError(f"{where}, line {number}: expected 'label:r,g,b:parts:actions', got {line!r}")
        name, color_text = fields[0], fields[1].strip()
        if name in seen:
            raise ExchangeFormatError(f"{where}, line {number}: label {name!r} is defined twice")
        names.append(name)
        seen.add(name)
        label = _label_of(name)
        if not color_text:
            if label in (FREE, NOT_FREE):
                raise ExchangeFormatError(f"{where}, line {number}: label {name!r} has no colour; expected r,g,b")
            continue
        color = _parse_color(color_text, f"{where}, line {number}")
        if color in colors and colors[color][1] != label:
            raise ExchangeFormatError(f"{where}, line {number}: {name!r} and {colors[color][0]!r} have one colour {color}")
        colors.setdefault(color, (name, label))
    order = tuple(_label_of(name) for name in names)
    if FREE not in order and NOT_FREE not in order:
        raise ExchangeFormatError(f"{where}: no label free or not_free among {names[:20]}; expected the labels free and not_free")
    if (0, 0, 0) not in colors:  # datumaro's VOC reader: black is the background unless a label has it
        colors[(0, 0, 0)] = ("background", IGNORE)
    return _Labelmap(colors=colors, order=order)


def _parse_color(text: str, where: str) -> tuple[int, int, int]:
    parts = text.split(",")
    try:
        values = tuple(int(p) for p in parts)
    except ValueError:
        values = ()
    if len(values) != 3 or not all(0 <= v <= 255 for v in values):
        raise ExchangeFormatError(f"{where}: expected a colour r,g,b of three integers 0 ... 255, got {text!r}")
    return values  # type: ignore[return-value]


def _png_shape(data: bytes, where: str) -> tuple[int, int]:
    try:
        with _pillow_pixels(), Image.open(io.BytesIO(data)) as image:
            if image.format != "PNG":
                raise ExchangeFormatError(f"{where}: a {image.format} image; expected a PNG mask")
            cols, rows = image.size
    except (UnidentifiedImageError, OSError, SyntaxError, ValueError) as error:
        raise ExchangeFormatError(f"{where}: not a readable PNG ({error})") from None
    return rows, cols


@contextlib.contextmanager
def _pillow_pixels() -> Iterator[None]:
    """Pillow's own decompression-bomb limit set to the workbench's, which the caller checked before.

    Pillow refuses (``DecompressionBombError``) images of more than twice its
    ``MAX_IMAGE_PIXELS`` (179 megapixels) and warns above it: with our limit
    raised by ``WORKBENCH_MAX_MEGAPIXELS`` beyond that, a mask we accept
    would still end in Pillow's error.
    """
    previous = Image.MAX_IMAGE_PIXELS
    Image.MAX_IMAGE_PIXELS = max_pixels()
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", Image.DecompressionBombWarning)
            yield
    finally:
        Image.MAX_IMAGE_PIXELS = previous


@dataclass(frozen=True)
class _ClassMask:
    """Decodes one ``SegmentationClass`` PNG to labels (a callable, for IncomingFrame.load)."""

    data: bytes = field(repr=False)
    where: str
    labelmap: _Labelmap

    def __call__(self) -> np.ndarray:
        check_image_bytes(self.data, what=self.where)
        try:
            with _pillow_pixels(), Image.open(io.BytesIO(self.data)) as image:
                image.load()
                mode = image.mode
                if mode in ("P", "PA", "RGBA", "LA"):
                    image = image.convert("RGB")  # a palette or alpha: the colours shown are what counts
                pixels = np.array(image) if image.mode in ("RGB", "L") else None
        except (UnidentifiedImageError, OSError, SyntaxError, ValueError, Image.DecompressionBombError) as error:
            raise ExchangeFormatError(f"{self.where}: not a readable PNG ({error})") from None
        if pixels is None:
            raise ExchangeFormatError(f"{self.where}: expected an RGB (or indexed) 8-bit PNG, got mode {mode!r}")
        if pixels.ndim == 2:
            return self._from_indices(pixels)
        return self._from_colors(pixels)

    def _from_colors(self, rgb: np.ndarray) -> np.ndarray:
        keys = (rgb[..., 0].astype(np.int32) << 16) | (rgb[..., 1].astype(np.int32) << 8) | rgb[..., 2]
        labels = self.labelmap.color_lut[keys]
        unknown = labels == _UNKNOWN
        if unknown.any():
            row, col = np.argwhere(unknown)[0]
            color = tuple(int(v) for v in rgb[row, col])
            named = self.labelmap.colors.get(color, (None, None))[0]
            what = (f"label {named!r}, which is not free, not_free or background" if named is not None
                    else "a colour that no label of labelmap.txt has")
            raise ExchangeFormatError(
                f"{self.where}: colour {color} ({what}) on {int(unknown.sum())} pixels, first at row {row}, "
                f"column {col}; expected only the colours of free, not_free and background"
            )
        return labels

    def _from_indices(self, indices: np.ndarray) -> np.ndarray:
        """A grey mask holds label numbers in labelmap.txt's order, as datumaro reads one."""
        lut = np.full(256, _UNKNOWN, np.uint8)
        for number, label in enumerate(self.labelmap.order[:256]):
            lut[number] = _UNKNOWN if label is None else label
        labels = lut[indices]
        unknown = labels == _UNKNOWN
        if unknown.any():
            row, col = np.argwhere(unknown)[0]
            raise ExchangeFormatError(
                f"{self.where}: grey value {int(indices[row, col])} (first at row {row}, column {col}) is not the "
                "number of a free, not_free or background label in labelmap.txt"
            )
        return labels
