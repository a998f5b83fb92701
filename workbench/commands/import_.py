"""``workbench import kitti|coco|cvat``: a KITTI road folder as a session; COCO or CVAT masks into a session's store.

``workbench import coco|cvat`` (at the end of this module) read a COCO RLE
JSON file or a CVAT "Segmentation mask 1.1" zip (``workbench.exchange``),
check everything against the session and the store, and write the masks in
one transaction, or nothing; see ``docs/exchange.md``.

``workbench import kitti``: a folder in the KITTI road layout becomes a session.

``DIR`` (or ``DIR/training``) holds ``image_2`` (left) and ``image_3``
(right), optionally ``calib`` (per-frame ``P2``/``P3``) and ``gt_image_2``
(``<cat>_road_<num>.png``). Frames are taken in file-name order and keep their
source names. Ground-truth masks become annotations with status ``imported``.
"""

from __future__ import annotations

import re
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import typer

from freepath.stereo import StereoCalibration

from workbench.commands._options import ANNOTATIONS_OPTION
from workbench.exchange import ImportStatus, IncomingFrame, NothingToImportError, SessionMismatchError, import_frames, read_coco, read_cvat
from workbench.exchange.common import _SHOWN, _decode_image
from workbench.store.annotations import AnnotationStore, FrameStatus, session_stem
from workbench.store.calibration_file import calibration_from_projections, check_calibration, read_calibration
from workbench.errors import WorkbenchError
from workbench.store.files import check_output
from workbench.store.limits import check_image_bytes, check_pixels, image_header_size
from workbench.store.session import EncodedImage, ImageFormat, SessionInfo, SessionReader, SessionWriter

IMAGE_SUFFIXES = {".png": ImageFormat.PNG, ".jpg": ImageFormat.JPEG, ".jpeg": ImageFormat.JPEG}


class LayoutError(WorkbenchError):
    """The folder is not in the expected layout."""

    exit_code = 3


@dataclass(frozen=True)
class _KittiFrame:
    name: str
    left: Path
    right: Path
    calib: Path | None
    ground_truth: Path | None


def kitti(
    directory: Path = typer.Argument(..., help="A KITTI road folder (holding image_2 and image_3, or training/)."),
    output: Path = typer.Option(..., "-o", "--output", help="The session to write, e.g. recordings/kitti.mcap."),
    annotations: Path = typer.Option(Path("annotations"), "--annotations", help="Annotation root."),
    calibration: Path | None = typer.Option(None, "--calibration", help="Calibration file; default: calib/ P2 and P3."),
    fps: float = typer.Option(10.0, "--fps", min=0.001, help="Frame rate to time-stamp the frames with."),
    overwrite: bool = typer.Option(False, "--overwrite", help="Replace OUTPUT and its imported annotations."),
) -> None:
    """Import a KITTI road folder (or a plain pair of image folders) as sessions, one per rig, with their ground truth.

    KITTI road's training set mixes rigs (1242x375 and 1226x370 frames with
    other projections); a session holds one rig, so every further rig becomes
    a session of its own beside OUTPUT, named after its image size
    (``kitti-1226x370.mcap``), its masks alongside.
    """
    rigs = _rigs(_scan(directory), explicit_calibration=calibration is not None)
    if calibration is not None and len(rigs) > 1:
        for rig in rigs[1:]:  # one calibration file is for one image size
            typer.echo(f"skipped {len(rig.frames)} frames of {rig.shape[1]}x{rig.shape[0]} ({_names(rig.frames)}): "
                       f"--calibration {calibration} is for the first rig's {rigs[0].shape[1]}x{rigs[0].shape[0]}")
        rigs = rigs[:1]
    outputs = _rig_outputs(output, rigs)
    for path in outputs:  # every session is checked before the first is written
        check_output(path, overwrite=overwrite, suffixes=(".mcap",), inputs=(calibration,))
    stores = [_checked_store(annotations, path, rig, overwrite=overwrite) for path, rig in zip(outputs, rigs)]
    for path, rig, store in zip(outputs, rigs, stores):
        _import_rig(path, rig, store is not None, annotations=annotations, calibration=calibration, fps=fps,
                    overwrite=overwrite)
    if len(rigs) > 1:
        typer.echo(f"{len(rigs)} rigs, one session each: " + ", ".join(
            f"{path} ({len(rig.frames)} frames of {rig.shape[1]}x{rig.shape[0]})" for path, rig in zip(outputs, rigs)))


@dataclass(frozen=True)
class _Rig:
    shape: tuple[int, int]
    frames: tuple[_KittiFrame, ...]


def _rigs(frames: list[_KittiFrame], *, explicit_calibration: bool) -> list[_Rig]:
    """The frames grouped by rig (image size and, from calib/, P2/P3), in the order each rig first appears."""
    groups: list[tuple[tuple[int, int], np.ndarray | None, list[_KittiFrame]]] = []
    for frame in frames:
        shape = _image_shape(frame.left)
        projections = None if explicit_calibration or frame.calib is None else _projections(frame.calib)
        for group_shape, group_projections, members in groups:
            same_calib = (projections is None and group_projections is None) or (
                projections is not None and group_projections is not None
                and np.allclose(projections, group_projections, rtol=1e-6, atol=1e-9))
            if group_shape == shape and same_calib:
                members.append(frame)
                break
        else:
            groups.append((shape, projections, [frame]))
    return [_Rig(shape=shape, frames=tuple(members)) for shape, _, members in groups]


def _rig_outputs(output: Path, rigs: list[_Rig]) -> list[Path]:
    """OUTPUT for the first rig; ``<stem>-COLSxROWS.mcap`` beside it for the others (``-2``... for a repeated size)."""
    stem = output.name[: -len(".mcap")] if output.name.lower().endswith(".mcap") else output.stem
    paths, seen = [output], {}
    for rig in rigs[1:]:
        size = f"{rig.shape[1]}x{rig.shape[0]}"
        seen[size] = seen.get(size, 0) + 1
        suffix = size if seen[size] == 1 and rig.shape != rigs[0].shape else f"{size}-{seen[size] + 1}"
        paths.append(output.with_name(f"{stem}-{suffix}.mcap"))
    return paths


def _names(frames: tuple[_KittiFrame, ...]) -> str:
    return ", ".join(f.name for f in frames[:5]) + (" ..." if len(frames) > 5 else "")


def _checked_store(annotations: Path, output: Path, rig: _Rig, *, overwrite: bool) -> AnnotationStore | None:
    """The rig's store checked before anything is written (a person's work refused, bad masks too); None without truth."""
    if not any(f.ground_truth for f in rig.frames):
        return None
    store = AnnotationStore(annotations, session_stem(output))
    _check_store(store, overwrite=overwrite)
    for frame in rig.frames:  # a bad mask fails the import before anything is written
        if frame.ground_truth is not None:
            _labels(frame.ground_truth, rig.shape)
    return store


def _import_rig(output: Path, rig: _Rig, has_truth: bool, *, annotations: Path, calibration: Path | None, fps: float,
                overwrite: bool) -> None:
    frames, shape = list(rig.frames), rig.shape
    calib, note = _calibration(frames, shape, calibration)
    info = SessionInfo(
        rig="KITTI road" if calib is not None else "image folders",
        devices=(str(frames[0].left.parent), str(frames[0].right.parent)),
        pixel_format=IMAGE_SUFFIXES[frames[0].left.suffix.lower()].value,
        image_shape=shape,
        fps=fps,
        start_time_ns=0,
    )
    period_ns = int(round(1e9 / fps))
    with SessionWriter(output, info=info, calibration=calib, overwrite=overwrite) as writer:
        for index, frame in enumerate(frames):
            left, right = _encoded(frame.left, shape), _encoded(frame.right, shape)
            time_ns = index * period_ns
            writer.write_frame(index, left, right, left_time_ns=time_ns, right_time_ns=time_ns, source_name=frame.name)
    typer.echo(f"{output}: {len(frames)} frames of {shape[1]}x{shape[0]}{note}")
    if not has_truth:
        return
    # Annotations only once the session is complete, so none point at a session that failed; all in one
    # transaction, bound to the new session (with --overwrite, the session it replaces gives up the folder).
    store = AnnotationStore.for_session(annotations, output)
    if overwrite:
        store.rebind()
    n_truth = 0
    with store.transaction() as txn:
        for index, frame in enumerate(frames):
            if frame.ground_truth is not None:
                txn.write(index, _labels(frame.ground_truth, shape), status=FrameStatus.IMPORTED,
                          capture_time_ns=index * period_ns, source_name=frame.name, force=overwrite)
                n_truth += 1
    typer.echo(f"{store.folder}: {n_truth} ground-truth masks imported")


def _scan(directory: Path) -> list[_KittiFrame]:
    root = directory / "training" if (directory / "training" / "image_2").is_dir() else directory
    left_dir, right_dir = root / "image_2", root / "image_3"
    if not left_dir.is_dir() or not right_dir.is_dir():
        raise LayoutError(
            f"{directory}: expected the KITTI road layout, a folder holding image_2/ (left) and image_3/ (right) "
            "images, or a training/ folder that does"
        )
    rights = {p.stem: p for p in right_dir.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES}
    frames = []
    for left in sorted(p for p in left_dir.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES):
        if left.stem not in rights:
            raise LayoutError(f"{left}: no right image {left.stem}.* in {right_dir}")
        calib = root / "calib" / f"{left.stem}.txt"
        frames.append(_KittiFrame(left.stem, left, rights[left.stem], calib if calib.is_file() else None, _truth_path(root, left.stem)))
    if not frames:
        raise LayoutError(f"{left_dir}: no PNG or JPEG images")
    return frames


def _truth_path(root: Path, name: str) -> Path | None:
    match = re.fullmatch(r"([a-z]+)_(\d+)", name)
    if not match:
        return None
    path = root / "gt_image_2" / f"{match[1]}_road_{match[2]}.png"
    return path if path.is_file() else None


def _image_shape(path: Path) -> tuple[int, int]:
    """(rows, cols) from the image's header (checked against the pixel limit), decoding only a file without one."""
    size = image_header_size(path)
    if size is not None:
        check_pixels(*size, what=str(path))
        return size
    image = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if image is None:
        raise LayoutError(f"{path}: not a readable PNG or JPEG image")
    return image.shape[:2]


def _encoded(path: Path, shape: tuple[int, int]) -> EncodedImage:
    """The file's bytes as they are (no re-encoding), after checking they decode to `shape`."""
    data = path.read_bytes()
    check_image_bytes(data, what=str(path))
    image = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    if image is None:
        raise LayoutError(f"{path}: not a readable PNG or JPEG image")
    if image.shape[:2] != shape:
        raise LayoutError(f"{path}: size {image.shape[1]}x{image.shape[0]} differs from the first frame's {shape[1]}x{shape[0]}")
    return EncodedImage(data, IMAGE_SUFFIXES[path.suffix.lower()])


def _labels(path: Path, shape: tuple[int, int]) -> np.ndarray:
    """KITTI road ground truth (BGR): magenta = road, red = valid non-road, black = don't care."""
    check_image_bytes(path, what=str(path))
    truth = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if truth is None or truth.shape[:2] != shape:
        found = "unreadable" if truth is None else f"{truth.shape[1]}x{truth.shape[0]}"
        raise LayoutError(f"{path}: expected a {shape[1]}x{shape[0]} RGB ground-truth PNG, got {found}")
    labels = np.full(shape, 255, dtype=np.uint8)
    valid = truth[..., 2] > 0
    labels[valid] = 0
    labels[valid & (truth[..., 0] > 0)] = 1
    return labels


def _calibration(frames: list[_KittiFrame], shape, calibration: Path | None) -> tuple[StereoCalibration | None, str]:
    if calibration is not None:
        return read_calibration(calibration).calibration, f", calibration from {calibration}"
    if frames[0].calib is None:
        return None, " (no calib/ folder: the session has no calibration)"
    calib = calibration_from_projections(*_projections(frames[0].calib), image_shape=shape)
    return check_calibration(calib, source=str(frames[0].calib)), f", calibration from {frames[0].calib.name}"


def _projections(path: Path) -> tuple[np.ndarray, np.ndarray]:
    values = {}
    for line in path.read_text().splitlines():
        key, _, rest = line.partition(":")
        values[key.strip()] = rest
    try:
        p2, p3 = (np.array(values[k].split(), dtype=np.float64).reshape(3, 4) for k in ("P2", "P3"))
    except (KeyError, ValueError):
        raise LayoutError(f"{path}: expected KITTI calibration lines 'P2: <12 numbers>' and 'P3: <12 numbers>'") from None
    return p2, p3


def _check_store(store: AnnotationStore, *, overwrite: bool) -> None:
    """Refuse to replace annotations a person has worked on; imported ones only with --overwrite."""
    existing = store.frames()
    worked = [r.index for r in existing if r.status in (FrameStatus.REVIEWED, FrameStatus.EDITED)]
    if worked:
        raise LayoutError(
            f"{store.folder}: frames {worked[:5]}{'...' if len(worked) > 5 else ''} are {FrameStatus.REVIEWED.value} or "
            f"{FrameStatus.EDITED.value}; not replacing them (move the folder or choose another output name)"
        )
    if existing and not overwrite:
        raise LayoutError(f"{store.folder}: annotations exist already; use --overwrite to replace the imported ones")


# --------------------------------------------------------------------------
# workbench import coco|cvat: masks from another annotation tool into the session's store
# --------------------------------------------------------------------------

IMPORT_SESSION_OPTION = typer.Option(..., "--session", help="The session (.mcap) the masks belong to.")
IMPORT_STATUS_OPTION = typer.Option(
    None, "--status", case_sensitive=False,
    help="Status of the imported masks; default: edited, and a proposal that comes back unchanged stays proposed.",
)
FORCE_OPTION = typer.Option(
    False, "--force", help="Replace edited, reviewed or imported masks that differ from the incoming ones."
)


def _import_command(kind: str, read, *, file_help: str, summary: str):
    """The ``import KIND`` command: one parameter list for every format; `read(data, source)` gives
    the incoming frames and the names of images without a mask."""

    def command(
        file: Path = typer.Argument(..., help=file_help),
        session: Path = IMPORT_SESSION_OPTION,
        annotations: Path = ANNOTATIONS_OPTION,
        status: ImportStatus | None = IMPORT_STATUS_OPTION,
        force: bool = FORCE_OPTION,
    ) -> None:
        frames, unannotated = read(file.read_bytes(), str(file))
        _import(frames, unannotated, file, session=session, annotations=annotations, status=status, force=force,
                kind=kind)

    command.__name__ = command.__qualname__ = f"import_{kind}"
    command.__doc__ = summary
    return command


def _read_cvat_frames(data: bytes, source: str):
    contents = read_cvat(data, source=source)
    return list(contents.frames), contents.unannotated


import_coco = _import_command(
    "coco", lambda data, source: (read_coco(data, source=source), ()),
    file_help="The COCO RLE JSON file to import.",
    summary="Import masks from COCO RLE JSON (images NNNNNN.png or with frame_index; categories free, not_free, ignore).",
)
import_cvat = _import_command(
    "cvat", _read_cvat_frames, file_help='The CVAT "Segmentation mask 1.1" zip to import.',
    summary='Import masks from a CVAT "Segmentation mask 1.1" zip (as CVAT exports it).',
)


def _import(frames: list[IncomingFrame], unannotated: Iterable[str], file: Path, *, session: Path, annotations: Path,
            status: ImportStatus | None, force: bool, kind: str) -> None:
    unannotated = tuple(unannotated)
    if not frames:
        raise NothingToImportError(f"{file}: no annotated images to import")
    frames_of = _session_frames(session)
    _check_against_session(frames, frames_of)
    store = AnnotationStore.for_session(annotations, session)
    origin = {"imported_from": {"format": kind, "file": file.name}}
    report = import_frames(store, frames, times_ns=frames_of.times_ns, sources=frames_of.sources, status=status,
                           force=force, origin=origin)
    shown_status = ImportStatus(status or ImportStatus.EDITED).value
    typer.echo(f"{store.folder}: {len(report.written)} masks imported from {file} as {shown_status}"
               + (f", {len(report.unchanged)} unchanged" if report.unchanged else ""))
    if unannotated:
        shown = ", ".join(unannotated[:_SHOWN]) + (" ..." if len(unannotated) > _SHOWN else "")
        typer.echo(f"skipped {len(unannotated)} images without a mask (not annotated in CVAT): {shown}")


@dataclass(frozen=True)
class _SessionFrames:
    """What an import needs of the session: its image size and each frame's capture time and source."""

    path: Path
    shape: tuple[int, int]
    times_ns: Mapping[int, int]
    sources: Mapping[int, str | None]


def _session_frames(path: Path) -> _SessionFrames:
    reader = SessionReader(path)
    times, sources, shape = {}, {}, None if reader.info is None else reader.info.image_shape
    for frame in reader.frames(decode=False):
        times[frame.index] = frame.left_time_ns
        sources[frame.index] = frame.source_name
        if shape is None:
            shape = _decode_image(frame.left, frame.index, path).shape[:2]
    if not times:
        raise SessionMismatchError(f"{path} has no frames to import masks for")
    return _SessionFrames(path=path, shape=shape, times_ns=times, sources=sources)


def _check_against_session(incoming: Sequence[IncomingFrame], session: _SessionFrames) -> None:
    """Every image names a frame of the session and has its size; else one error listing them."""
    unknown = [f for f in incoming if f.index not in session.times_ns]
    if unknown:
        indices = ", ".join(str(f.index) for f in unknown[:_SHOWN]) + (" ..." if len(unknown) > _SHOWN else "")
        others = f" and {len(unknown) - 1} more images" if len(unknown) > 1 else ""
        verb = "name frames" if others else "names frame"
        has = f"{len(session.times_ns)} frames, indices {min(session.times_ns)} ... {max(session.times_ns)}"
        raise SessionMismatchError(
            f"{unknown[0].where}{others} {verb} {indices}, which {session.path} does not have (it has {has}); "
            "nothing was written"
        )
    rows, cols = session.shape
    wrong = [f for f in incoming if f.shape != session.shape]
    if wrong:
        first = wrong[0]
        raise SessionMismatchError(
            f"{first.where}: {first.shape[1]}x{first.shape[0]}, the session's images are {cols}x{rows}"
            + (f" ({len(wrong)} images differ)" if len(wrong) > 1 else "") + "; nothing was written"
        )
