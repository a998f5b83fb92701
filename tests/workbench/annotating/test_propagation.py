"""Propagation in annotate: the previous frame's mask is warped before it seeds, and the settings say so.

The page and ``annotate --strokes`` go through the same Annotator, so the
batch rebuilds the page's warped-seeded mask exactly.
"""

from __future__ import annotations

import dataclasses
import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from starlette.testclient import TestClient

from freepath import synthetic
from freepath.metrics import FREE, NOT_FREE
from freepath.propagation import PropagationParams, warp_mask
from freepath.proposal import ProposalParams, image_similarity, propose
from tests.workbench.annotating.test_server import (
    BASE,
    PORT,
    TOKEN,
    click,
    request_for,
    shown_mask,
)
from tests.workbench.commands.test_annotate import COMMON, METHODS, RIG, annotate, write_session
from workbench.annotating.core import (
    PROPAGATION,
    Annotator,
    Previous,
    jsonable,
    seed_params,
)
from workbench.annotating.server import create_app
from workbench.commands.annotate import open_labelling
from workbench.store.annotations import AnnotationStore

N_FRAMES = 3


@pytest.fixture(scope="module")
def session(tmp_path_factory) -> Path:
    return write_session(tmp_path_factory.mktemp("session") / "walk.mcap", n_frames=N_FRAMES)


@pytest.fixture
def labelling(session, tmp_path):
    opened, _ = open_labelling(request_for(session, tmp_path / "ann"))
    yield opened
    opened.close()


def store(root: Path) -> AnnotationStore:
    return AnnotationStore(root, "walk")


def test_the_batch_seeds_each_frame_with_the_previous_mask_warped_and_records_how(session, tmp_path):
    root = tmp_path / "ann"
    result = annotate(session, "--annotations", root, *COMMON)
    assert result.exit_code == 0, result.output
    first, second = store(root).get(0), store(root).get(1)
    assert first.params[PROPAGATION] is None and first.params["previous_frame"] is None
    assert second.params["previous_frame"] == 0
    assert second.params[PROPAGATION] == jsonable(PropagationParams())
    expected = seed_params(ProposalParams(), Previous(0, np.zeros((2, 2), np.uint8), np.zeros((2, 2), np.uint8)),
                           PropagationParams())
    assert second.params["proposal"] == jsonable(expected)  # the warp's erosion, gate and refiner


def test_the_annotator_proposes_from_the_warped_mask(labelling):
    annotator: Annotator = labelling.annotator
    frames = [labelling._frame(i).products for i in (0, 1)]
    mask = annotator.propose(frames[0], None, []).mask
    previous = Previous(0, mask, frames[0].left)
    proposal = annotator.propose(frames[1], previous, [])
    assert proposal.used_previous
    warp = warp_mask(mask, frames[0].left, frames[1].left, params=annotator.propagation)
    assert image_similarity(warp.image, frames[1].left) >= annotator.propagation.min_similarity
    by_hand = propose(frames[1].left, frames[1].disparity, frames[1].results,
                      params=seed_params(annotator.proposal, previous, annotator.propagation),
                      previous=warp.mask, previous_image=warp.image)
    assert np.array_equal(proposal.mask, by_hand.mask)
    assert annotator.settings(proposal, previous)[PROPAGATION] == jsonable(annotator.propagation)
    # without propagation the mask seeds as it is, and the settings say so
    unwarped = dataclasses.replace(annotator, propagation=None)
    plain = unwarped.propose(frames[1], previous, [])
    assert plain.used_previous and unwarped.settings(plain, previous)[PROPAGATION] is None
    assert unwarped.settings(plain, previous)["proposal"] == jsonable(annotator.proposal)


def test_an_unrelated_previous_frame_is_kept_apart_by_the_gate(labelling):
    annotator: Annotator = labelling.annotator
    products = labelling._frame(1).products
    other = synthetic.render(synthetic.easy_world(texture_seed=7), dataclasses.replace(RIG, pitch_rad=0.4))
    image = np.repeat(other.left[..., None], 3, axis=2)
    previous = Previous(0, other.labels.copy(), image)
    proposal = annotator.propose(products, previous, [])
    assert not proposal.used_previous
    settings = annotator.settings(proposal, previous)
    assert settings[PROPAGATION] is None and settings["previous_frame"] is None
    assert settings["proposal"] == jsonable(annotator.proposal)  # proposed as a frame without a previous one
    alone = annotator.propose(products, None, [])
    assert np.array_equal(proposal.mask, alone.mask)


def test_a_person_choosing_the_previous_mask_gets_it_unwarped(labelling):
    annotator: Annotator = labelling.annotator
    products = labelling._frame(1).products
    chosen = Previous(0, annotator.propose(labelling._frame(0).products, None, []).mask, None)
    proposal = annotator.propose(products, chosen, [])
    settings = annotator.settings(proposal, chosen)
    assert settings[PROPAGATION] is None and settings["proposal"]["previous_min_overlap"] == 0.0
    by_hand = propose(products.left, products.disparity, products.results,
                      params=dataclasses.replace(annotator.proposal, previous_min_overlap=0.0), previous=chosen.mask)
    assert np.array_equal(proposal.mask, by_hand.mask)


def test_the_batch_rebuilds_the_pages_warped_mask(session, tmp_path):
    root = tmp_path / "ann"
    labelling, _ = open_labelling(request_for(session, root))
    app = create_app(labelling, token=TOKEN, host="127.0.0.1", port=PORT)
    try:
        with TestClient(app, base_url=BASE, headers={"X-Workbench-Token": TOKEN}) as client:
            assert client.post("/api/frames/0/accept", json={"expected_version": None}).status_code == 200
            batch_root = tmp_path / "batch"
            shutil.copytree(root, batch_root)
            before = shown_mask(labelling, 1)
            strokes = [click(before, NOT_FREE), click(before, FREE)]
            state = client.post("/api/frames/1/strokes", json={"strokes": strokes, "expected_version": None}).json()
            assert state["previous_frame"] == 0
    finally:
        labelling.close()
    record = store(root).get(1)
    assert record.params[PROPAGATION] == jsonable(PropagationParams())
    path = tmp_path / "strokes.json"
    path.write_text(json.dumps([{**s, "frame": 1} for s in strokes]))
    result = annotate(session, "--annotations", batch_root, "--strokes", path, "--methods", ",".join(METHODS), *COMMON)
    assert result.exit_code == 0, result.output
    assert np.array_equal(store(batch_root).read_mask(1), store(root).read_mask(1))
    assert dict(store(batch_root).get(1).params) == dict(record.params)
