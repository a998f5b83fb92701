"""``workbench demo``: the whole chain on the built-in synthetic world, record -> annotate -> compare.

Each step runs the real command in-process and prints it, so the output is
also a recipe for one's own recordings:

1. ``workbench record --source synthetic``: a short walk into ``demo.mcap``;
2. ``workbench annotate``: masks proposed from the detectors' agreement; then
   the world's exact masks play the person: in each round the simulated
   annotator clicks the middle of the largest wrong region of every frame
   still below the target IoU, the clicks go to ``annotate --strokes``, and
   at the end every frame is accepted (``--accept all``);
3. ``workbench compare``: the three detectors against those masks, with a
   Rerun report and JSON.

Everything goes to one folder (``recordings/demo`` by default). An earlier
demo there is set aside while the chain runs and removed when it has
finished, or put back if a step fails.
"""

from __future__ import annotations

import contextlib
import functools
import os
import shlex
import shutil
import uuid
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import typer
from rich.console import Console
from rich.table import Table

from freepath.proposal import free_iou, simulated_click

from workbench.store import strokes as stroke_file
from workbench.store.files import write_atomic
from workbench.store.annotations import AnnotationStore
from workbench.errors import UsageError, WorkbenchError
from workbench.commands._options import DEFAULT_METHODS, methods_option, parse_methods, parse_size
from workbench.capture.sources import synthetic_walk

DEMO_FOLDER = Path("recordings") / "demo"
SESSION_NAME = "demo.mcap"
TARGET_IOU = 0.9
CLICK_RADIUS_PX = 6.0


class DemoError(WorkbenchError):
    """A step of the demo failed, or its folder cannot be replaced."""

    exit_code = 1


@dataclass(frozen=True)
class _Round:
    """One round of simulated corrections: clicks made and the masks' IoU against the world after it."""

    clicks: int
    mean_iou: float
    min_iou: float
    below_target: int


def demo(
    ctx: typer.Context,
    output: Path = typer.Option(DEMO_FOLDER, "-o", "--output", help="Folder for everything the demo writes."),
    count: int = typer.Option(6, "--count", min=1, max=300, help="Frames of the synthetic walk (record --count)."),
    size: str = typer.Option("640x480", "--size", help="Image size, COLSxROWS."),
    methods: str = methods_option("Methods to compare (the proposals use annotate's default)", default=DEFAULT_METHODS),
    rounds: int = typer.Option(3, "--rounds", min=0, max=20, help="Rounds of simulated clicks."),
    num_disparities: int = typer.Option(64, "--num-disparities", min=16, help="Matcher range, a multiple of 16."),
    overwrite: bool = typer.Option(False, "--overwrite", help="Replace OUTPUT if it holds an earlier demo."),
) -> None:
    """Run the whole chain on the synthetic world: record, annotate (a simulated person clicks), compare.

    Writes OUTPUT/demo.mcap (the session), OUTPUT/annotations/demo/ (masks
    and index.sqlite3), OUTPUT/strokes-N.json (the clicks of each round),
    OUTPUT/annotate.rrd (the proposals), OUTPUT/annotate-round-N.rrd (each
    round of clicks) and OUTPUT/compare.rrd (Rerun), OUTPUT/compare.json.
    """
    shape = parse_size(size)
    specs = parse_methods(methods)
    _check_output(output, overwrite=overwrite)
    console = Console()
    with _fresh_folder(output):
        rounds_done = _chain(console, ctx.find_root().command, output, shape=shape, n_frames=count, specs=specs,
                             rounds=rounds, num_disparities=num_disparities)
    _print_end(console, output, rounds_done)


@contextlib.contextmanager
def _fresh_folder(output: Path):
    """An empty `output` for the chain; an earlier one is set aside and comes back if the chain fails."""
    aside = output.with_name(f".{output.name}.{uuid.uuid4().hex[:8]}.old") if output.exists() else None
    if aside is not None:
        os.replace(output, aside)
    output.mkdir(parents=True)
    try:
        yield
    except BaseException:
        shutil.rmtree(output, ignore_errors=True)
        if aside is not None:
            os.replace(aside, output)
        raise
    if aside is not None:
        shutil.rmtree(aside, ignore_errors=True)


def _check_output(output: Path, *, overwrite: bool) -> None:
    if output.exists() and not output.is_dir():
        raise UsageError("-o/--output", "a folder for the demo's files", str(output))
    if output.is_dir() and any(output.iterdir()) and not overwrite:
        raise DemoError(f"{output} already holds files (an earlier demo?); pass --overwrite to replace it")
    if not output.parent.exists():
        output.parent.mkdir(parents=True)


def _chain(console: Console, app, folder: Path, *, shape, n_frames: int, specs, rounds: int, num_disparities: int):
    run = functools.partial(_run, console, app)
    session = folder / SESSION_NAME
    root = folder / "annotations"
    rows, cols = shape
    common = ["--num-disparities", str(num_disparities), "--camera-height-m", "1.5"]
    console.rule("1. record")
    run("record", "--source", "synthetic", "--size", f"{cols}x{rows}", "--count", str(n_frames),
         "-o", str(session))
    console.rule("2. annotate")
    run("annotate", str(session), "--batch", "--annotations", str(root), "--report", str(folder / "annotate.rrd"),
         *common)
    truth = {frame.index: frame.labels for frame in synthetic_walk(shape, n_frames=n_frames)}
    store = AnnotationStore.for_session(root, session)
    history = [_score(store, truth, clicks=0)]
    for number in range(1, rounds + 1):
        clicks = _clicks(store, truth)
        if not clicks:
            break
        path = folder / f"strokes-{number}.json"
        write_atomic(path, stroke_file.write_strokes_json(clicks))
        run("annotate", str(session), "--annotations", str(root), "--strokes", str(path),
             "--report", str(folder / f"annotate-round-{number}.rrd"), *common)
        history.append(_score(store, truth, clicks=len(clicks)))
    run("annotate", str(session), "--annotations", str(root), "--accept", "all", *common)
    console.rule("3. compare")
    run("compare", str(session), "--annotations", str(root), "--methods", ",".join(s.label for s in specs),
         "-o", str(folder / "compare.rrd"), "--json", str(folder / "compare.json"), *common)
    return history


def _run(console: Console, app, *args: str) -> None:
    """Run one workbench command in-process, as typed on the command line.

    `app` is the command line's root command, taken from the demo's own
    context: a command does not import the app that assembles it.
    """
    # typer, not rich: rich wraps at the terminal's width and reads "[...]" in paths as markup, and the
    # line is meant to be pasted back into a shell.
    typer.secho(f"$ workbench {shlex.join(args)}", bold=True)
    with contextlib.suppress(SystemExit):
        code = app.main(args=list(args), prog_name="workbench", standalone_mode=False)
        if code:  # guard has already printed the error
            raise DemoError(f"the demo stopped: `workbench {args[0]}` failed with exit code {code}")


def _clicks(store: AnnotationStore, truth: dict[int, np.ndarray]) -> list[stroke_file.StrokeRecord]:
    """One simulated click per frame whose mask is below the target IoU against the world's truth."""
    clicks = []
    for index, labels in truth.items():
        mask = store.read_mask(index)
        if free_iou(mask, labels) >= TARGET_IOU:
            continue
        click = simulated_click(mask, labels, radius_px=CLICK_RADIUS_PX)
        if click is not None:
            clicks.append(stroke_file.StrokeRecord.from_stroke(index, click))
    return clicks


def _score(store: AnnotationStore, truth: dict[int, np.ndarray], *, clicks: int) -> _Round:
    ious = np.array([free_iou(store.read_mask(i), labels) for i, labels in truth.items()])
    return _Round(clicks=clicks, mean_iou=float(ious.mean()), min_iou=float(ious.min()),
                  below_target=int(np.count_nonzero(ious < TARGET_IOU)))


def _print_end(console: Console, output: Path, history: list[_Round]) -> None:
    table = Table(title="annotation against the world's exact masks (free-path IoU)")
    for column in ("round", "clicks", "mean IoU", "min IoU", f"frames < {TARGET_IOU}"):
        table.add_column(column, justify="right")
    for number, entry in enumerate(history):
        table.add_row("proposal" if number == 0 else str(number), str(entry.clicks), f"{entry.mean_iou:.3f}",
                      f"{entry.min_iou:.3f}", str(entry.below_target))
    console.rule("done")
    console.print(table)
    console.print(  # unwrapped and literal: its `rerun PATH` commands are for pasting
        f"Files in {output}/:\n"
        f"  {SESSION_NAME}            the session   -> rerun {shlex.quote(str(output / SESSION_NAME))}  (or open it in Foxglove)\n"
        f"  annotations/demo/    masks (palette PNG) and index.sqlite3, every status, stroke and change\n"
        f"  annotate.rrd         seeds and proposals        -> rerun {shlex.quote(str(output / 'annotate.rrd'))}\n"
        f"  annotate-round-N.rrd each round's clicks and corrected masks (N = 1...)\n"
        f"  strokes-N.json       the clicks of round N, as `workbench annotate --strokes` reads them\n"
        f"  compare.rrd          the detectors against the masks -> rerun {shlex.quote(str(output / 'compare.rrd'))}\n"
        f"  compare.json         the same metrics as JSON",
        soft_wrap=True, markup=False, highlight=False,
    )
