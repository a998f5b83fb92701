"""``workbench export coco|cvat``: a session's masks as COCO RLE JSON or a CVAT "Segmentation mask 1.1" zip.

Masks are on the session's rectified left image; ``--images DIR`` writes those
images under the same names, so that a CVAT task made from them matches the
annotations. The formats are written by ``workbench.exchange``;
``docs/exchange.md`` describes them and the round trip through CVAT.
"""

from __future__ import annotations

import json
import os
from collections.abc import Iterator, Sequence
from pathlib import Path

import cv2
import typer

from freepath.stereo import rectification_maps, rectify

from workbench.commands._options import ANNOTATIONS_OPTION
from workbench.errors import UsageError
from workbench.exchange import ExportFrame, NothingToExportError, SessionMismatchError, coco_document, cvat_archive, frame_name
from workbench.exchange.common import _SHOWN, _decode_image
from workbench.store.annotations import AnnotationStore, FrameRecord, FrameStatus
from workbench.store.files import OutputExistsError, OutputIsInputError, check_output, write_atomic
from workbench.store.session import SessionReader, session_calibration

SESSION_ARGUMENT = typer.Argument(..., help="The session (.mcap) the masks belong to, e.g. recordings/walk.mcap.")
EXPORT_STATUS_OPTION = typer.Option(
    None, "--status", help="Only frames of these statuses, comma-separated (proposed,edited,reviewed,imported); default: all."
)
IMAGES_OPTION = typer.Option(
    None, "--images", help="Also write each exported frame's rectified left image as DIR/NNNNNN.png (to make the CVAT task from)."
)
OVERWRITE_OPTION = typer.Option(False, "--overwrite", help="Replace OUTPUT (and images in --images DIR) if they exist.")


def _export_command(kind: str, *, output_help: str, summary: str):
    """The ``export KIND`` command: one parameter list for every format."""

    def command(
        session: Path = SESSION_ARGUMENT,
        output: Path = typer.Option(..., "-o", "--output", help=output_help),
        annotations: Path = ANNOTATIONS_OPTION,
        status: str | None = EXPORT_STATUS_OPTION,
        images: Path | None = IMAGES_OPTION,
        overwrite: bool = OVERWRITE_OPTION,
    ) -> None:
        _export(session, output, annotations=annotations, status=status, images=images, overwrite=overwrite, kind=kind)

    command.__name__ = command.__qualname__ = f"export_{kind}"
    command.__doc__ = summary
    return command


export_coco = _export_command(
    "coco", output_help="The COCO JSON file to write, e.g. walk.json.",
    summary="Export a session's masks as COCO RLE JSON (categories free and not_free; other pixels are ignore).",
)
export_cvat = _export_command(
    "cvat", output_help='The CVAT "Segmentation mask 1.1" zip to write, e.g. walk.zip.',
    summary='Export a session\'s masks as a CVAT "Segmentation mask 1.1" zip, to upload as annotations of a CVAT task.',
)


def _export(session: Path, output: Path, *, annotations: Path, status: str | None, images: Path | None,
            overwrite: bool, kind: str) -> None:
    suffix = ".json" if kind == "coco" else ".zip"
    check_output(output, overwrite=overwrite, suffixes=(suffix,), inputs=(session,))
    statuses = _parse_statuses(status)
    reader = SessionReader(session)
    store = AnnotationStore.for_session(annotations, session)
    records = [r for r in store.frames() if statuses is None or r.status in statuses]
    if not records:
        which = "" if statuses is None else f" with status {', '.join(sorted(s.value for s in statuses))}"
        raise NothingToExportError(f"no annotated frames{which} of session {store.session_stem!r} in {store.folder}")
    shape = None if reader.info is None else reader.info.image_shape
    frames = [_export_frame(store, record, shape) for record in records]
    if images is not None:
        _check_images_folder(images, store.folder, session=session, overwrite=overwrite)
        _write_images(reader, [r.index for r in records], images, overwrite=overwrite)
    if kind == "coco":
        payload = (json.dumps(coco_document(frames, session_stem=store.session_stem), indent=1) + "\n").encode("utf-8")
    else:
        payload = cvat_archive(frames)
    write_atomic(output, payload)
    typer.echo(f"{output}: {len(frames)} frames of {store.folder}" + (f", images in {images}" if images else ""))


def _export_frame(store: AnnotationStore, record: FrameRecord, shape: tuple[int, int] | None) -> ExportFrame:
    mask = store.read_mask(record.index)
    if shape is not None and mask.shape != shape:
        raise SessionMismatchError(
            f"{store.mask_path(record.index)}: {mask.shape[1]}x{mask.shape[0]}, the session's images are "
            f"{shape[1]}x{shape[0]}; is the store of another session?"
        )
    return ExportFrame(index=record.index, mask=mask, capture_time_ns=record.capture_time_ns, status=record.status)


def _check_images_folder(folder: Path, store_folder: Path, *, session: Path, overwrite: bool) -> Path:
    """Check ``--images DIR`` before anything is written; make it if missing.

    DIR is never the session's store folder or a folder in it (the store's
    mask PNGs have the images' names), nor in any other annotation store,
    even with `overwrite` (:func:`workbench.store.files.check_output`).

    Raises
    ------
    workbench.store.files.OutputIsInputError
    workbench.store.files.OutputError
        DIR is a file, or cannot be made.
    """
    here, store = Path(os.path.realpath(folder)), Path(os.path.realpath(store_folder))
    if here == store or store in here.parents:
        raise OutputIsInputError(
            f"--images {folder} is the annotation store {store_folder} of {session} (or a folder in it), whose mask "
            "PNGs are the inputs of this export; choose another folder, nothing was written"
        )
    return check_output(folder, overwrite=overwrite, option="--images", inputs=(session,), folder=True)


def _parse_statuses(text: str | None) -> frozenset[FrameStatus] | None:
    if text is None:
        return None
    allowed = ", ".join(s.value for s in FrameStatus)
    try:
        statuses = frozenset(FrameStatus(part.strip().lower()) for part in text.split(",") if part.strip())
    except ValueError:
        raise UsageError("--status", f"a comma-separated list of {allowed}", text) from None
    if not statuses:
        raise UsageError("--status", f"a comma-separated list of {allowed}", text)
    return statuses


def _write_images(reader: SessionReader, indices: Sequence[int], folder: Path, *, overwrite: bool) -> None:
    """Each frame's rectified left image (the image its mask is on) as ``folder/NNNNNN.png``.

    `folder` was checked by :func:`_check_images_folder`; an existing image
    is replaced only with `overwrite`, and never when it is an input (the
    session, or a file of an annotation store through a link).
    """
    paths = {index: folder / f"{frame_name(index)}.png" for index in indices}
    existing = [p for p in paths.values() if p.exists()]
    if existing and not overwrite:
        more = f" (and {len(existing) - 1} more of the images)" if len(existing) > 1 else ""
        raise OutputExistsError(f"{existing[0]}{more}", option="--images")
    for path in existing:
        check_output(path, overwrite=True, option="--images", inputs=(reader.path,))
    present = {frame.index for frame in reader.frames(decode=False)}  # check all before writing one
    missing = [i for i in indices if i not in present]
    if missing:
        raise SessionMismatchError(
            f"frames {missing[:_SHOWN]}{'...' if len(missing) > _SHOWN else ''} are annotated but not in {reader.path}"
        )
    # A session without calibration has no rectification: its masks (e.g. imported ones) are on the stored image.
    maps = rectification_maps(session_calibration(reader, None)) if reader.calibration is not None else None
    folder.mkdir(parents=True, exist_ok=True)
    for frame in _wanted_frames(reader, set(indices)):
        left = _decode_image(frame.left, frame.index, reader.path)
        if maps is not None:
            left = rectify(maps, left, _decode_image(frame.right, frame.index, reader.path))[0]
        ok, png = cv2.imencode(".png", left)
        if not ok:
            raise OSError(f"cannot encode frame {frame.index}'s image as PNG")
        write_atomic(paths[frame.index], png.tobytes())
    if maps is None:
        typer.echo(f"{reader.path} has no calibration: the images in {folder} are its stored left images")


def _wanted_frames(reader: SessionReader, wanted: set[int]) -> Iterator:
    return (frame for frame in reader.frames(decode=False) if frame.index in wanted)
