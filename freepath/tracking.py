"""What a run of consecutive frames carries from one frame to the next: stateful detectors and smoothed certainty."""

from __future__ import annotations

import dataclasses
from collections import Counter

import numpy as np

import freepath
from freepath import detectors
from freepath.shared import SharedProducts
from freepath.temporal import TemporalParams, TemporalState, plane_change_px, smooth_certainty


class Tracker:
    """What one run carries from a frame to the next: stateful detectors' state and the smoothed certainties.

    The registry is stateless; a run keeps one Tracker, calls
    :meth:`start_frame` with each frame's index, in order, and runs the
    detectors through :meth:`detect`. A detector registered with a ``track``
    hook (ransac's Kalman plane track) gets the state its previous frame
    returned. Everything is dropped when a frame does not follow the
    previous one (a gap, a new chunk of frames).

    Parameters
    ----------
    tracking : bool
        Pass each frame's state of a stateful detector to the next (ransac:
        Se & Brady's dynamic recalibration); False = every frame on its own
        (a fresh fit).
    temporal : TemporalParams or None
        Smooth every detector's certainty along the frames
        (:func:`freepath.temporal.smooth_certainty`); None = not.
    """

    def __init__(self, *, tracking: bool = True, temporal: TemporalParams | None = None) -> None:
        self.tracking = tracking
        self.temporal = temporal
        self._last_index: int | None = None
        self._states: dict[str, object] = {}
        self._smoothed: dict[str, TemporalState] = {}
        self._plane_seen: dict[str, tuple[float, float, float]] = {}
        #: Restarts of each track (a detector's state or certainty filter) so far, by label: for the summary.
        self.resets: Counter = Counter()

    def start_frame(self, index: int) -> None:
        """Announce frame `index`; a frame that is not the previous one's successor drops the carried state."""
        if self._last_index is not None and index != self._last_index + 1:
            self.reset()
        self._last_index = index

    def reset(self) -> None:
        """Drop everything carried (the next frame starts new tracks)."""
        self._states.clear()
        self._smoothed.clear()
        self._plane_seen.clear()

    def state(self, label: str) -> object | None:
        """The state `label`'s detector returned on the last frame (ransac: its ``PlaneState``), or None."""
        return self._states.get(label)

    def plane_state(self, label: str = "ransac") -> object | None:
        """The ransac track after the last frame, or None (:meth:`state` of `label`)."""
        return self.state(label)

    def detect(
        self, label: str, name: str, disparity: np.ndarray, *, params: object, image: np.ndarray | None,
        shared: SharedProducts | None = None,
    ) -> freepath.DetectionResult:
        """Run detector `name` under `label`'s carried state, and update it (`shared`: see :func:`freepath.detect`)."""
        if self.tracking and detectors.get_method(name).track is not None:
            result, self._states[label] = detectors.track(
                name, disparity, state=self._states.get(label), params=params, image=image, shared=shared
            )
        else:
            result = freepath.detect(name, disparity, params=params, image=image, shared=shared)
        if self.temporal is None:
            return result
        return self._smooth(label, result)

    def _smooth(self, label: str, result: freepath.DetectionResult) -> freepath.DetectionResult:
        """The result with its certainty filtered over the frames and the decision taken on it."""
        plane = result.ground_plane()
        reset = False
        if plane is not None:
            previous = self._plane_seen.get(label)
            jump = previous is not None and plane_change_px(previous, plane, shape=result.certainty.shape) > (
                self.temporal.reset_plane_px
            )
            reset = jump or not all(np.isfinite(plane))
            self._plane_seen[label] = plane
        before = self._smoothed.get(label)
        smoothed, state = smooth_certainty(result.certainty, state=before, params=self.temporal, reset=reset)
        if state.frames == 1:
            self.resets[label] += 1
        self._smoothed[label] = state
        free = (smoothed >= np.float32(self.temporal.free_threshold)) & result.roi
        return dataclasses.replace(result, certainty=smoothed, free=free)

