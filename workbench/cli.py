"""The ``workbench`` command line: assembles the commands, one module each."""

from __future__ import annotations

import typer

from . import __version__, demo
from .errors import guard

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


def main() -> None:
    app()
