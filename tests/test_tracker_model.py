"""The world model's batched tracker keeps the camera tracker's track: fed the real tracker's detections, it reads the
same gates at the same binnings, frame after frame, through tracking, coasting, a search and the re-acquisition."""

from __future__ import annotations

import numpy as np
import pytest

from kurl_msgs.config import load_config
from kurl_msgs.wire import TrackerState
from policy_export.tracker_model import TrackerModel
from sim_bridge.tracker import SEARCH_CENTRES, CameraTracker, TrackerConfig
from tests.synthetic_frames import synthetic_grab

CAM = load_config().camera


def synthetic_frames(seed: int, blob: tuple[int, int], path: list[tuple[float, float] | None]):
    """Grabbers of frames with a dark blob (half-sizes `blob`) at each pixel of `path` (None: no frame arrives)."""
    rng = np.random.default_rng(seed)
    for centre in path:
        yield None if centre is None else synthetic_grab([(round(centre[0]), round(centre[1]), *blob)], rng)


def run_both(path, gimbals, blob, seed=0, cfg: TrackerConfig | None = None):
    """The real tracker on synthetic frames and the batched one (N = 1) fed its detections; per frame:
    (real report, batched gate, binning, valid, state)."""
    real = CameraTracker(CAM, cfg)
    real.designate(gimbals[0])
    model = TrackerModel(1, CAM, cfg)
    model.designate(slice(None), gimbals[0][None])
    out = []
    for grab, gimbal in zip(synthetic_frames(seed, blob, path), gimbals):
        g = gimbal[None]
        report = real.process(grab, gimbal)
        if grab is None:
            model.no_frame(np.array([0]))
            out.append((report, None, None, None, model.state[0]))
            continue
        centroid, front, sigma, length, _ = model.predict(slice(None), g)
        gate, binning, valid = model.gate(slice(None), centroid, front, sigma, length)
        found = report.detection
        model.update(
            slice(None),
            np.array([found is not None]),
            np.array([found.centroid_px if found else (0.0, 0.0)]),
            np.array([found.area_px if found else 0.0]),
            g,
            box_px=np.array([(found.box.width, found.box.height) if found else (0.0, 0.0)]),
        )
        out.append((report, gate[0], binning[0], valid[0], model.state[0]))
    return out


@pytest.mark.parametrize(
    "cfg",
    [*(TrackerConfig(search_centre=rule) for rule in SEARCH_CENTRES), TrackerConfig(merge_area_ratio=1.6)],
    ids=[*SEARCH_CENTRES, "merges"],
)
def test_gates_binnings_and_states_follow_the_real_tracker_through_a_loss_and_a_search(cfg):
    # a 48 x 24 px vehicle moving right and up, the camera panning and zooming; 12 frames without video; then the
    # vehicle again, found by the search; around the prediction and at the image centre
    frames = 40
    path = [(512.0 + 6.0 * k, 384.0 - 2.0 * k) for k in range(frames)]
    for k in range(12, 24):
        path[k] = None
    gimbals = [np.array([-12.0 - 0.01 * k, 30.0 + 0.02 * k, 0.0, 200.0 + 2.0 * k]) for k in range(frames)]
    runs = run_both(path, gimbals, blob=(24, 12), cfg=cfg)
    states, binnings = set(), set()
    for k, (report, gate, binning, valid, state) in enumerate(runs):
        assert state == report.state, k
        states.add(TrackerState(state))
        if gate is None:
            assert report.gate is None
            continue
        assert valid and report.gate is not None, k
        real_gate = (report.gate.x0, report.gate.y0, report.gate.x1, report.gate.y1)
        assert binning == report.binning, k
        np.testing.assert_allclose(gate, real_gate, atol=binning, err_msg=f"frame {k}")
        binnings.add(int(binning))
    assert states == {TrackerState.TRACKING, TrackerState.COASTING, TrackerState.SEARCHING}
    assert len(binnings) >= 2  # the search read a wider gate at a coarser binning
    assert runs[-1][0].state == TrackerState.TRACKING  # re-acquired


@pytest.mark.parametrize("zoom", [60.0, 300.0])
def test_a_target_that_never_shows_leaves_the_track_searching_with_a_growing_gate(zoom):
    gimbal = np.array([-11.0, 0.0, 0.0, zoom])
    path = [(512.0, 384.0)] * 3 + [(900.0, 700.0)] * 12  # the vehicle jumps far out of the gate
    runs = run_both(path, [gimbal] * len(path), blob=(10, 5))
    widths = [gate[2] - gate[0] for _, gate, _, _, _ in runs[3:]]
    assert all(r.detection is None for r, *_ in runs[4:])
    assert runs[-1][4] == TrackerState.SEARCHING
    assert widths[-1] > widths[0]
    for report, gate, binning, _, _ in runs:
        real_gate = (report.gate.x0, report.gate.y0, report.gate.x1, report.gate.y1)
        assert binning == report.binning
        np.testing.assert_allclose(gate, real_gate, atol=binning)


def test_tracks_are_independent_rows():
    # three tracks in one batch, each as it would be alone
    model = TrackerModel(3, CAM)
    gimbal = np.array([[-11.0, 0.0, 0.0, 50.0], [-20.0, 90.0, 5.0, 150.0], [-11.0, -30.0, 0.0, 400.0]])
    model.designate(slice(None), gimbal)
    alone = TrackerModel(1, CAM)
    alone.designate(slice(None), gimbal[1:2])
    model.predict(slice(None), gimbal)
    alone.predict(slice(None), gimbal[1:2])
    centroid, area = np.array([[30.0, -12.0]] * 3), np.array([400.0] * 3)
    model.update(slice(None), np.array([False, True, False]), centroid, area, gimbal)
    alone.update(slice(None), np.array([True]), centroid[:1], area[:1], gimbal[1:2])
    both = model.gate(slice(None), *model.predict(slice(None), gimbal)[:4])
    one = alone.gate(slice(None), *alone.predict(slice(None), gimbal[1:2])[:4])
    np.testing.assert_array_equal(both[0][1], one[0][0])
    assert both[1][1] == one[1][0]
    assert list(model.state) == [TrackerState.COASTING, TrackerState.TRACKING, TrackerState.COASTING]
