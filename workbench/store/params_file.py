"""Parameter files: overrides of the detectors' settings, written by ``workbench tune``, read with ``--params``.

The file is JSON::

    {"version": 1,
     "methods": {"ransac": {"threshold_px": 1.2, "max_tilt_deg": 20.0},
                 "fuzzy": {"free_threshold": 0.45}}}

Each method, any registered detector (:func:`freepath.method_names`), has
its entries replace top-level fields of its registered settings dataclass
(``freepath.get_method(name).params_type``: ``FuzzyParams``, ``RansacParams``...)
after the rig's own settings are made (:func:`freepath.rig_params`), so that
everything not named keeps the rig's value. Only
scalar fields (int, float, bool, str, an Enum by its value, or null where the
field may be None) can be set (the fuzzy trapezoids' corners are such
fields, ``smooth_g1`` ... ``very_small_g4``); nested settings (the curb's
plane fit, the paper units) cannot. The values are checked by the
dataclass itself. See docs/tune.md.
"""

from __future__ import annotations

import dataclasses
import enum
import json
import math
import os
import types
import typing
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

from freepath.detectors import get_method, method_names
from freepath.errors import InvalidParameterError

from workbench.store.files import JsonInputError, parse_json
from workbench.errors import WorkbenchError

if typing.TYPE_CHECKING:
    from freepath.rig import RigParams

VERSION = 1
_SCALARS = (bool, int, float, str)


class ParamsFileError(WorkbenchError):
    """A parameter file that cannot be read or does not fit the detectors' settings."""

    exit_code = 3


class ParamsFileExistsError(WorkbenchError):
    """The parameter file to write exists and --overwrite was not given."""

    exit_code = 4

    def __init__(self, path: Path) -> None:
        super().__init__(f"{path} exists; pass --overwrite to replace it")


@dataclass(frozen=True)
class ParamsFile:
    """Overrides of the detectors' settings, by method and field.

    Attributes
    ----------
    methods : dict of str to dict of str to value
        Per method, its overridden fields and their values (Enums as
        members), checked against the settings classes.
    source : str
        Where they came from (a path, or ``"tune"``), for messages.
    """

    methods: Mapping[str, Mapping[str, object]]
    source: str = "parameters"

    def apply(self, params: RigParams) -> RigParams:
        """`params` with the overrides applied; a value the settings refuse names the file, method and field."""
        replaced = {}
        for method, fields in self.methods.items():
            settings = params.for_method(method)
            if settings is None:  # a detector registered after `params` were made: its defaults
                settings = get_method(method).params_type()
            try:
                replaced[method] = dataclasses.replace(settings, **fields)
            except InvalidParameterError as error:
                raise ParamsFileError(f"{self.source}: methods.{method}: {error}") from None
        return params.replaced(replaced)

    def to_json(self) -> dict:
        """The file's document (Enums by value)."""
        methods = {
            method: {name: (value.value if isinstance(value, enum.Enum) else value) for name, value in fields.items()}
            for method, fields in self.methods.items()
        }
        return {"version": VERSION, "methods": methods}


def tunable_fields(settings_type: type) -> dict[str, object]:
    """The top-level fields of a settings dataclass a parameter file may set, with their types.

    A field qualifies when its type is int, float, bool, str or an Enum,
    optionally ``| None``.
    """
    hints = typing.get_type_hints(settings_type)
    out = {}
    for field in dataclasses.fields(settings_type):
        kind = _scalar_kind(hints.get(field.name))
        if kind is not None:
            out[field.name] = hints[field.name]
    return out


def read_params_file(path: str | os.PathLike, *, rig: RigParams | None = None) -> ParamsFile:
    """Read and check a parameter file: its methods and fields, and its values against `rig` when given.

    Raises
    ------
    ParamsFileError
        Not JSON (or an integer of more digits than Python reads), not
        version 1, an unknown method or field (the message lists the valid
        ones), a value of the wrong type; values the
        settings refuse are reported by :meth:`ParamsFile.apply`, which is
        called here once to check them.
    OSError
        The file cannot be read.
    workbench.store.limits.LimitExceededError
        JSON nested deeper than :func:`workbench.store.limits.max_json_depth`.
    """
    path = Path(path)
    text = path.read_bytes()
    try:
        document = parse_json(text, source=str(path), expected="a JSON parameter file (see docs/tune.md)")
    except JsonInputError as error:
        raise ParamsFileError(str(error)) from None
    parsed = parse_params(document, source=str(path))
    if rig is not None:
        parsed.apply(rig)  # values the dataclasses refuse, reported now
    return parsed


def parse_params(document: object, *, source: str) -> ParamsFile:
    """A parameter file's JSON document checked against the registered detectors' settings classes (see :func:`read_params_file`)."""
    expected = '{"version": 1, "methods": {"METHOD": {"FIELD": VALUE, ...}, ...}}'
    if not isinstance(document, dict) or set(document) != {"version", "methods"}:
        raise ParamsFileError(f"{source}: expected {expected}")
    if document["version"] != VERSION:
        raise ParamsFileError(f"{source}: version {document['version']!r} is not supported (expected {VERSION})")
    methods = document["methods"]
    if not isinstance(methods, dict):
        raise ParamsFileError(f"{source}: 'methods' must be an object, {expected}")
    known = {name: get_method(name).params_type for name in method_names()}
    out = {}
    for method, fields in methods.items():
        if method not in known:
            raise ParamsFileError(f"{source}: unknown method {method!r}; valid: {', '.join(known)}")
        if not isinstance(fields, dict):
            raise ParamsFileError(f"{source}: methods.{method} must be an object of FIELD: VALUE")
        valid = tunable_fields(known[method])
        checked = {}
        for name, value in fields.items():
            if name not in valid:
                raise ParamsFileError(
                    f"{source}: methods.{method}: unknown or non-scalar field {name!r}; valid: {', '.join(valid)}"
                )
            checked[name] = _convert(value, valid[name], where=f"{source}: methods.{method}.{name}")
        out[method] = checked
    return ParamsFile(methods=out, source=source)


def write_params_file(path: str | os.PathLike, params: ParamsFile, *, overwrite: bool = False):
    """Write `params` atomically as JSON (a URL: one PUT); refuse an existing file unless `overwrite`."""
    from workbench.store import locations

    path = locations.as_location(path)
    if locations.exists(path) and not overwrite:
        raise ParamsFileExistsError(path)
    text = json.dumps(params.to_json(), indent=1, allow_nan=False) + "\n"
    locations.write_bytes(path, text.encode("utf-8"))
    return path


def load_params(path: str | os.PathLike | None, rig: RigParams) -> RigParams:
    """`rig` with the parameter file at `path` applied (``--params``); `rig` itself when no path."""
    return rig if path is None else read_params_file(path, rig=rig).apply(rig)


# ----------------------------------------------------------------- internals


def _scalar_kind(hint) -> type | None:
    """The scalar type a hint allows (int, float, bool, str or an Enum), None for anything else."""
    if typing.get_origin(hint) in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(hint) if a is not type(None)]
        return _scalar_kind(args[0]) if len(args) == 1 else None
    if isinstance(hint, type) and (hint in _SCALARS or issubclass(hint, enum.Enum)):
        return hint
    return None


def _convert(value: object, hint, *, where: str) -> object:
    """A JSON value as the field's type: ints for float fields, Enums from their values, None if allowed."""
    kind = _scalar_kind(hint)
    optional = typing.get_origin(hint) in (typing.Union, types.UnionType)
    if value is None:
        if optional:
            return None
        raise ParamsFileError(f"{where}: null is not allowed; expected a {kind.__name__}")
    if issubclass(kind, enum.Enum):
        choices = [member.value for member in kind]
        try:
            return kind(value)
        except ValueError:
            raise ParamsFileError(f"{where}: {value!r} is not one of {choices}") from None
    if kind is float and isinstance(value, (int, float)) and not isinstance(value, bool):
        if not math.isfinite(value):
            raise ParamsFileError(f"{where}: expected a finite number, got {value!r}")
        return float(value)
    if kind in (int, str, bool) and isinstance(value, kind) and not (kind is int and isinstance(value, bool)):
        return value
    raise ParamsFileError(f"{where}: expected a {kind.__name__}, got {value!r}")
