"""Exchange of free-path masks with other annotation tools: COCO RLE JSON and CVAT zips, both directions.

Two formats, so that masks can be corrected in another tool (CVAT) and
brought back without loss:

* ``workbench.exchange.coco``: COCO RLE JSON, RLE exactly as pycocotools
  writes it (``encode_rle``, ``decode_rle``, ``coco_document``, ``read_coco``).
* ``workbench.exchange.cvat``: CVAT "Segmentation mask 1.1" zips
  (``cvat_archive``, ``read_cvat``), their palettes and the checks of zip
  members against the limits.
* ``workbench.exchange.merge``: incoming masks into the annotation store
  (``import_frames``), everything checked before anything is written.
* ``workbench.exchange.common``: the errors, ``ExportFrame``,
  ``IncomingFrame``, ``ImportStatus``, ``frame_name``.

The commands ``workbench export coco|cvat`` and ``workbench import coco|cvat``
are ``workbench.commands.export`` and ``workbench.commands.import_``;
``docs/exchange.md`` describes the formats and the round trip through CVAT.
"""

from __future__ import annotations

from workbench.exchange.coco import CATEGORY_IDS, coco_document, decode_rle, encode_rle, read_coco, rle_counts, rle_counts_from_string, rle_counts_to_string
from workbench.exchange.common import (
    ExchangeError,
    ExchangeFormatError,
    ExportFrame,
    ImportConflictError,
    ImportStatus,
    IncomingFrame,
    NothingToExportError,
    NothingToImportError,
    SessionMismatchError,
    frame_name,
)
from workbench.exchange.cvat import COLORS_RGB, CvatContents, cvat_archive, read_cvat, voc_instance_color
from workbench.exchange.merge import ImportReport, import_frames

__all__ = [
    "CATEGORY_IDS",
    "COLORS_RGB",
    "CvatContents",
    "ExchangeError",
    "ExchangeFormatError",
    "ExportFrame",
    "ImportConflictError",
    "ImportReport",
    "ImportStatus",
    "IncomingFrame",
    "NothingToExportError",
    "NothingToImportError",
    "SessionMismatchError",
    "coco_document",
    "cvat_archive",
    "decode_rle",
    "encode_rle",
    "frame_name",
    "import_frames",
    "read_coco",
    "read_cvat",
    "rle_counts",
    "rle_counts_from_string",
    "rle_counts_to_string",
    "voc_instance_color",
]
