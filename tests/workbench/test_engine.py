"""The engine's rules that need no cluster: chunks, the choice of engine, states along runs, what travels."""

from __future__ import annotations

import pickle

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from workbench import engine
from workbench.engine import ChunkFailedError, EngineChoice, EngineKind, chunk_size, cut_chunks, open_engine
from workbench.errors import UsageError


@given(st.sets(st.integers(0, 200), max_size=60), st.integers(1, 9), st.integers(0, 5))
@settings(max_examples=200, deadline=None)
def test_chunks_cover_the_frames_in_order_never_span_a_gap_and_number_the_runs(frames, size, run_start):
    chunks = cut_chunks("s.mcap", 3, frames, size=size, run_start=run_start)
    assert [f for c in chunks for f in c.frames] == sorted(frames)
    assert all(1 <= len(c.frames) <= size for c in chunks)
    assert all(np.all(np.diff(c.frames) == 1) for c in chunks)  # consecutive inside a chunk
    for before, after in zip(chunks, chunks[1:]):
        gap = after.frames[0] != before.frames[-1] + 1
        assert after.run == before.run + gap  # a new run exactly where the frames jump
    assert not chunks or chunks[0].run == run_start
    assert all(c.session == "s.mcap" and c.session_position == 3 for c in chunks)


def test_chunk_payloads_and_descriptions():
    chunks = cut_chunks("walk.mcap", 0, [5, 6, 7, 9], size=2, payload=lambda frames: sum(frames))
    assert [(c.frames, c.payload, c.run) for c in chunks] == [((5, 6), 11, 0), ((7,), 7, 0), ((9,), 9, 1)]
    assert chunks[0].describe() == "session walk.mcap, frames 5 to 6" and chunks[2].describe() == "session walk.mcap, frame 9"
    with pytest.raises(UsageError, match="at least 1 frame"):
        cut_chunks("walk.mcap", 0, [1], size=0)


@pytest.mark.parametrize(("total", "workers", "expected"), [(28, 1, 4), (28, 2, 3), (300, 2, 4), (5, 2, 1), (0, 3, 1)])
def test_chunk_size_shares_the_frames_among_the_workers(total, workers, expected):
    assert chunk_size(total, workers, most=4) == expected


def test_the_engine_choice():
    assert EngineChoice().kind is EngineKind.SERIAL
    assert EngineChoice(workers=2).kind is EngineKind.LOCAL
    assert EngineChoice(scheduler="tcp://10.0.0.5:8786").kind is EngineKind.CLUSTER
    with pytest.raises(UsageError, match="either --workers or --scheduler"):
        EngineChoice(workers=2, scheduler="tcp://10.0.0.5:8786")
    with pytest.raises(UsageError, match="scheduler address"):
        EngineChoice(scheduler=" ")


def test_the_environment_names_the_scheduler_unless_workers_are_asked(monkeypatch):
    from workbench.commands._options import engine_choice

    monkeypatch.setenv(engine.SCHEDULER_ENV, "tcp://10.0.0.5:8786")
    assert engine_choice(None, None).scheduler == "tcp://10.0.0.5:8786"
    assert engine_choice(2, None) == EngineChoice(workers=2)
    monkeypatch.delenv(engine.SCHEDULER_ENV)
    assert engine_choice(None, None).kind is EngineKind.SERIAL


def _prepare(chunk):
    return [10 * i for i in chunk.frames]


def _finish(chunk, prepared, state):
    total = (state or 0) + sum(prepared)
    return (chunk.frames, total), total


def _fail(chunk):
    if 7 in chunk.frames:
        raise ValueError("frame 7 is bad")
    return []


def test_serially_the_state_goes_along_each_run_and_starts_afresh_at_a_gap():
    chunks = cut_chunks("a.mcap", 0, [0, 1, 2, 3, 8, 9], size=2)
    with open_engine(EngineChoice()) as running:
        chained = list(running.map(chunks, _prepare, _finish, chained=True))
        alone = list(running.map(chunks, _prepare, _finish, chained=False))
    assert chained == [((0, 1), 10), ((2, 3), 60), ((8, 9), 170)]
    assert alone == [((0, 1), 10), ((2, 3), 50), ((8, 9), 170)]
    assert running.record.engine == "serial" and running.record.chunks == 6


def test_a_failing_chunk_is_named_and_keeps_the_exit_code_of_its_error():
    chunks = cut_chunks("bad.mcap", 0, range(10), size=3)
    with open_engine(EngineChoice()) as running, pytest.raises(ChunkFailedError) as caught:
        list(running.map(chunks, _fail, _finish, chained=False))
    assert str(caught.value).startswith("session bad.mcap, frames 6 to 8: ValueError: frame 7 is bad")
    again = pickle.loads(pickle.dumps(caught.value))  # raised on a worker, unpickled on the client
    assert str(again) == str(caught.value) and again.exit_code == caught.value.exit_code


@pytest.mark.parametrize("shape", [(7, 13), (240, 320)])
def test_masks_travel_as_png_exactly(shape):
    mask = np.random.default_rng(0).integers(0, 4, size=shape, dtype=np.uint8)
    data = engine.png_bytes(mask)
    np.testing.assert_array_equal(engine.png_array(data, shape=shape), mask)
    with pytest.raises(engine.EngineError, match=f"expected {shape[1] + 1}x{shape[0]}"):
        engine.png_array(data, shape=(shape[0], shape[1] + 1))  # refused from the header, before inflating
    with pytest.raises(engine.EngineError, match="not a PNG"):
        engine.png_array(b"garbage" * 10, shape=shape)


def test_blas_is_held_to_one_thread_where_openblas_is_loaded():
    import cv2  # noqa: F401 - OpenCV's wheel links OpenBLAS

    held = engine.hold_blas_threads()
    assert held >= 1 or not engine._loaded_libraries("openblas")


def test_what_a_process_keeps_is_rebuilt_when_its_file_is_rewritten(tmp_path):
    path = tmp_path / "walk.mcap"
    path.write_bytes(b"first")
    built = []

    def build():
        built.append(path.read_bytes())
        return built[-1]

    assert engine.worker_cached(("test", str(path)), build, source=path) == b"first"
    assert engine.worker_cached(("test", str(path)), build, source=path) == b"first" and len(built) == 1
    path.write_bytes(b"second, longer")
    assert engine.worker_cached(("test", str(path)), build, source=path) == b"second, longer" and len(built) == 2
    for i in range(engine.WORKER_CACHE_ENTRIES + 1):  # bounded: the oldest keys go
        engine.worker_cached(("other", i), lambda: i)
    assert len(engine._WORKER_CACHE) == engine.WORKER_CACHE_ENTRIES
