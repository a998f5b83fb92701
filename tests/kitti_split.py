"""The held-apart KITTI frames of issue 15's seeded split, through annotate's pipeline, shared by the tests that score them."""

from __future__ import annotations

import functools
import tempfile
import warnings
from pathlib import Path

from tests.conftest import data_path


@functools.lru_cache(maxsize=2)
def held_apart_frames(methods: tuple[str, ...]) -> list:
    """``(products, truth)`` of each held-apart frame (``split_frames(holdout=0.3, seed=0)``, tune's defaults).

    The 28 frames are imported with ``workbench import kitti``; each goes through the workbench pipeline at 128
    disparities with `methods` at their settings for the rig at a camera height of 1.65 m.
    """
    from typer.testing import CliRunner

    from freepath.errors import FreepathWarning
    from freepath.rig import calibration_rig_params
    from freepath.stereo import StereoParams, rectification_maps
    from workbench import cli
    from workbench.commands.tune import split_frames
    from workbench.pipeline import Pipeline
    from workbench.store.annotations import AnnotationStore
    from workbench.store.session import SessionReader, session_calibration

    kitti = data_path("kitti_road_train")
    with tempfile.TemporaryDirectory() as folder:
        session, root = Path(folder) / "kitti.mcap", Path(folder) / "annotations"
        result = CliRunner().invoke(cli.app, ["import", "kitti", str(kitti), "-o", str(session), "--annotations", str(root)])
        assert result.exit_code == 0, result.output
        reader = SessionReader(session)
        calib = session_calibration(reader, None)
        pipeline = Pipeline(maps=rectification_maps(calib), stereo=StereoParams(num_disparities=128), methods=methods,
                            params=calibration_rig_params(calib, height_m=1.65, num_disparities=128))
        store = AnnotationStore.for_session(root, session)
        _, held = split_frames([frame.index for frame in reader.frames()], holdout=0.3, seed=0)
        out = []
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", FreepathWarning)
            for frame in reader.frames():
                if frame.index in held:
                    out.append((pipeline.process(frame), store.read_mask(frame.index)))
    return out
