"""The ``workbench`` command line: assembles the commands, one module each."""

from __future__ import annotations

import typer

from workbench import __version__
from workbench.commands import annotate, calibrate, compare, demo, detect, export, import_ as importing, info, record, recover
from workbench.commands import tune
from workbench.errors import guard

app = typer.Typer(
    name="workbench",
    help="Record, annotate and compare free-path detectors on stereo recordings.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)


def _version(value: bool) -> None:
    if value:
        typer.echo(f"workbench {__version__}")
        raise typer.Exit()


@app.callback()
def _root(
    version: bool = typer.Option(False, "--version", callback=_version, is_eager=True, help="Show the version and exit."),
) -> None:
    """Record, annotate and compare free-path detectors on stereo recordings."""


app.command("demo")(guard(demo.demo))
app.command("record")(guard(record.record))
app.command("calibrate")(guard(calibrate.calibrate))
app.command("detect")(guard(detect.detect))
app.command("annotate")(guard(annotate.annotate))
app.command("compare")(guard(compare.compare))
app.command("tune")(guard(tune.tune))
app.command("info")(guard(info.info))
app.command("recover")(guard(recover.recover))

import_app = typer.Typer(help="Import a data set as a session.", no_args_is_help=True)
import_app.command("kitti")(guard(importing.kitti))
import_app.command("coco")(guard(importing.import_coco))
import_app.command("cvat")(guard(importing.import_cvat))
app.add_typer(import_app, name="import")

export_app = typer.Typer(help="Export a session's masks for other annotation tools (COCO RLE JSON, CVAT zip).", no_args_is_help=True)
export_app.command("coco")(guard(export.export_coco))
export_app.command("cvat")(guard(export.export_cvat))
app.add_typer(export_app, name="export")


def main() -> None:
    app()


if __name__ == "__main__":  # `python -m workbench.cli ...`, as the signal tests run it
    main()
