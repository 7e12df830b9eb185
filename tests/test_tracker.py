"""The camera's tracker reads pixels: it follows what it sees, misses what the pixels do not show, searches after a
loss, can be captured by another vehicle, and never reads the simulator's truth."""

from __future__ import annotations

import ast
import math
from pathlib import Path

import numpy as np
import pytest

from kurl_msgs import geometry as geo
from kurl_msgs.config import load_config
from kurl_msgs.wire import TrackerState
from sim_bridge.camera import Camera
from sim_bridge.render import PixelRegion, standoff_view, vehicle_image
from sim_bridge.simulator import Simulator, reports_target
from sim_bridge.tracker import CameraTracker, TrackerConfig, detection_threshold, find_blobs
from tests.synthetic_frames import synthetic_grab

CFG = load_config()
CAM = CFG.camera
CENTRE = np.array([CAM.image_width_px / 2.0, CAM.image_height_px / 2.0])


def aimed_gimbal(view) -> np.ndarray:
    pitch, yaw = geo.look_angles((view.target_pos - view.camera_pos)[None])
    return np.array([pitch[0], yaw[0], 0.0, view.zoom])


def track_static(view, frames: int, seed: int, gimbal: np.ndarray | None = None, tracker: CameraTracker | None = None):
    """Designate at the image centre, run `frames` frames of a still scene; the reports."""
    camera = Camera(CAM)
    gimbal = aimed_gimbal(view) if gimbal is None else gimbal
    tracker = tracker or CameraTracker(CAM)
    tracker.designate(gimbal)
    rng = np.random.default_rng(seed)
    reports = []
    for _ in range(frames):
        camera.expose(view, tuple(int(v) for v in rng.integers(0, 1024, 2)))
        reports.append(tracker.process(camera.capture, gimbal))
    return reports


def on_target(report, view) -> bool:
    return reports_target(report.detection, vehicle_image(view, CAM), CAM)


def detection_rate(zoom: float, **view_fields) -> float:
    """Share of frames 3..5 after designation in which the tracker reports the true target, over 24 aspects."""
    hits = total = 0
    for i in range(24):
        view = standoff_view(CFG, zoom, bearing_deg=37.0 * i, target_heading_deg=15.0 * i, **view_fields)
        for report in track_static(view, 5, seed=i)[2:]:
            hits += on_target(report, view)
            total += 1
    return hits / total


def test_detection_rate_falls_steeply_below_20x_and_is_near_certain_from_50x() -> None:
    # The vehicle spans ~9 px at 50x and 1-2 px at 10x; the detector's false-alarm budget sets its threshold.
    rates = {zoom: detection_rate(zoom) for zoom in (10.0, 15.0, 20.0, 50.0, 150.0, 400.0)}
    assert rates[10.0] <= 0.1
    assert rates[15.0] < 0.6
    assert rates[10.0] < rates[15.0] < rates[20.0]
    assert min(rates[50.0], rates[150.0], rates[400.0]) >= 0.95, rates


@pytest.mark.parametrize(
    "condition",
    [{"angular_rate_deg_s": 400.0, "blur_direction_deg": 30.0}, {"visibility_m": 150.0}, {"defocus_px": 9.0}],
    ids=["motion_blur", "haze", "defocus"],
)
def test_a_target_the_render_makes_undetectable_is_not_reported(condition) -> None:
    assert detection_rate(50.0) >= 0.95
    assert detection_rate(50.0, **condition) <= 0.2


def test_it_follows_a_target_moving_through_the_frame_from_pixels_only() -> None:
    camera = Camera(CAM)
    start = standoff_view(CFG, 150.0, target_heading_deg=90.0)
    gimbal = aimed_gimbal(start)  # the camera does not move: the target crosses the frame
    tracker = CameraTracker(CAM)
    tracker.designate(gimbal)
    rng = np.random.default_rng(1)
    errors = []
    for k in range(40):
        east = 1.0 * k  # 10 m/s east: about 9 px per frame at 150x
        view = standoff_view(CFG, 150.0, target_heading_deg=90.0)
        view = type(view)(**{**view.__dict__, "target_pos": np.array([0.0, east, 0.0])})
        camera.expose(view, tuple(int(v) for v in rng.integers(0, 1024, 2)))
        report = tracker.process(camera.capture, gimbal)
        assert report.state == TrackerState.TRACKING, k
        truth = np.array(vehicle_image(view, CAM).centre) - CENTRE
        errors.append(math.dist(report.detection.centroid_px, truth))
    moved = math.dist(vehicle_image(view, CAM).centre, vehicle_image(start, CAM).centre)
    assert moved > 150  # it crossed a good part of the frame
    assert np.median(errors) < 6.0 and max(errors) < 12.0


def test_after_a_loss_out_of_view_it_reports_nothing_until_the_search_finds_the_target() -> None:
    view = standoff_view(CFG, 150.0)
    gimbal = aimed_gimbal(view)
    camera = Camera(CAM)
    tracker = CameraTracker(CAM)
    reports = track_static(view, 4, seed=2, gimbal=gimbal, tracker=tracker)
    assert reports[-1].state == TrackerState.TRACKING
    for _ in range(20):  # the signal is lost: no frames
        assert tracker.process(None, gimbal).detection is None
    assert tracker.state == TrackerState.SEARCHING
    away = gimbal + np.array([0.0, 6.0, 0.0, 0.0])  # the camera ended the loss looking 6° off: target out of view
    view_away = standoff_view(CFG, 150.0, aim_offset_deg=(0.0, 6.0))
    rng = np.random.default_rng(3)
    for _ in range(10):
        camera.expose(view_away, tuple(int(v) for v in rng.integers(0, 1024, 2)))
        report = tracker.process(camera.capture, away)
        assert report.detection is None and report.state == TrackerState.SEARCHING
    back = []
    for _ in range(8):  # the camera comes back: the search gate holds the target again
        camera.expose(view, tuple(int(v) for v in rng.integers(0, 1024, 2)))
        back.append(tracker.process(camera.capture, gimbal))
    first = next(i for i, r in enumerate(back) if r.detection is not None)
    assert all(on_target(r, view) for r in back[first:])


def test_a_vehicle_passing_through_the_gate_takes_the_track_and_that_frame_is_lost() -> None:
    base = standoff_view(CFG, 150.0, target_heading_deg=0.0)
    gimbal = aimed_gimbal(base)
    camera = Camera(CAM)
    tracker = CameraTracker(CAM)
    rng = np.random.default_rng(4)

    def frame(target_east: float, other: tuple[float, float] | None):
        view = type(base)(
            **{
                **base.__dict__,
                "target_pos": np.array([0.0, target_east, 0.0]),
                "distractors": () if other is None else ((other[0], other[1], 0.0),),
            }
        )
        camera.expose(view, tuple(int(v) for v in rng.integers(0, 1024, 2)))
        return view, tracker.process(camera.capture, gimbal)

    tracker.designate(gimbal)
    for _ in range(4):
        view, report = frame(0.0, (0.0, 60.0))  # the other vehicle 60 m away: not in the gate
        assert on_target(report, view)
    # the target drives off fast behind a building (it leaves the image); the other vehicle stops where it was
    view, report = frame(400.0, (0.0, 1.5))
    assert report.detection is not None and not on_target(report, view)
    assert not reports_target(report.detection, vehicle_image(view, CAM), CAM)


def test_measured_false_alarm_rate_against_the_threshold() -> None:
    # Ground without the target (the camera 6° off it): the share of frames with a detection at a 1 % budget.
    camera = Camera(CAM)
    rng = np.random.default_rng(5)
    budget, frames, alarms = 0.01, 200, 0
    for _ in range(frames):
        view = standoff_view(CFG, 200.0, bearing_deg=float(rng.uniform(0, 360)), aim_offset_deg=(0.0, 6.0))
        camera.expose(view, tuple(int(v) for v in rng.integers(0, 1024, 2)))
        pixels = camera.capture(PixelRegion(400, 300, 528, 428), 1)
        alarms += bool(find_blobs(pixels, 34.0, detection_threshold(budget, pixels.size), -1.0))
    # clutter's tails are heavier than Gaussian noise's: allow some excess, but a detector that ignores its
    # threshold alarms in most frames
    assert alarms / frames <= 10 * budget


def test_the_threshold_is_a_neyman_pearson_budget_over_the_pixels() -> None:
    tau = detection_threshold(1e-3, 10_000)
    assert 10_000 * (1 - 0.5 * math.erfc(-tau / math.sqrt(2))) == pytest.approx(1e-3, rel=1e-6)
    assert detection_threshold(1e-3, 100_000) > tau  # more pixels, a higher threshold for the same frame rate


def test_on_synthetic_pixels_with_no_renderer_at_all() -> None:
    # The tracker's only view of the world is the FrameGrabber: a numpy image with a dark blob on noise.
    rng = np.random.default_rng(6)
    gimbal = np.array([-12.0, 30.0, 0.0, 100.0])
    tracker = CameraTracker(CAM, TrackerConfig())
    tracker.designate(gimbal)
    for k in range(15):
        x, y = 512 + 3 * k, 384 - 2 * k
        report = tracker.process(synthetic_grab([(x, y, 9, 4)], rng), gimbal)
        assert report.state == TrackerState.TRACKING
        assert math.dist(report.detection.centroid_px, (x - 512.0, y - 384.0)) < 1.0


def test_in_a_gate_vibration_has_grown_a_nearer_smaller_blob_takes_the_track() -> None:
    # The target jumps 40 px either side of the centre frame after frame (vibration the encoders do not report), so
    # the prediction's σ grows to ~60 px. Then the target comes 70 px right of the prediction and a blob of 40 % of
    # its area 20 px left of it: nearest-neighbour association takes the blob (the collapses under vibration start so;
    # weighing the size as well was measured to lengthen other losses, and was left out).
    rng = np.random.default_rng(6)
    gimbal = np.array([-12.0, 30.0, 0.0, 100.0])
    tracker = CameraTracker(CAM, TrackerConfig())
    tracker.designate(gimbal)
    for k in range(30):
        report = tracker.process(synthetic_grab([(512 + (40 if k % 2 else -40), 384, 9, 4)], rng), gimbal)
        assert report.state == TrackerState.TRACKING
    x = 512.0 + 15.4  # where the α-β filter predicts the target after the last jump (its σ is ~63 px)
    report = tracker.process(synthetic_grab([(round(x + 70), 384, 9, 4), (round(x - 20), 384, 5, 2)], rng), gimbal)
    assert report.state == TrackerState.TRACKING
    assert abs(report.detection.centroid_px[0] - (round(x - 20) - 512.0)) < 2.0


def _crossing_track(cfg: TrackerConfig, seed: int) -> tuple[CameraTracker, np.ndarray, np.random.Generator]:
    """A tracker that has followed a target crossing the image at 6 px a frame for 20 frames (synthetic pixels)."""
    rng = np.random.default_rng(seed)
    gimbal = np.array([-12.0, 30.0, 0.0, 100.0])
    tracker = CameraTracker(CAM, cfg)
    tracker.designate(gimbal)
    for k in range(20):
        assert tracker.process(synthetic_grab([(452 + 6 * k, 384, 9, 4)], rng), gimbal).state == TrackerState.TRACKING
    return tracker, gimbal, rng


@pytest.mark.parametrize("search_centre", ["prediction", "boresight", "alternate"])
def test_a_search_looks_around_its_prediction_or_at_the_image_centre(search_centre) -> None:
    # A target crossing at 6 px a frame is lost for 12 frames (a search): the gate is centred where the α-β filter
    # carried it at its rate, or at the image centre, or (alternate) the two frame by frame.
    tracker, gimbal, rng = _crossing_track(TrackerConfig(search_centre=search_centre), 8)
    for _ in range(12):
        tracker.process(None, gimbal)
    at_centre = []
    for misses in (12, 13):  # the misses before each of the two frames
        report = tracker.process(synthetic_grab([], rng), gimbal)
        assert report.state == TrackerState.SEARCHING
        gate_centre_x = 0.5 * (report.gate.x0 + report.gate.x1)
        assert abs(gate_centre_x - 512.0) < 4.0 or gate_centre_x > 512.0 + 6 * 20, misses
        at_centre.append(abs(gate_centre_x - 512.0) < 4.0)
    assert (
        at_centre
        == {"prediction": [False, False], "boresight": [True, True], "alternate": [True, False]}[search_centre]
    )


def test_an_unknown_search_centre_is_refused() -> None:
    with pytest.raises(ValueError, match="search_centre"):
        TrackerConfig(search_centre="centre")


def _past_a_parked_vehicle(cfg: TrackerConfig) -> tuple[list, list[float]]:
    """The crossing target (6 px a frame along row 384) drives past a vehicle of its size parked 30 px ahead, its
    box touching the target's path (rows 388-395): the reports of 10 frames and the target's true x."""
    tracker, gimbal, rng = _crossing_track(cfg, 8)
    reports, truth = [], []
    for k in range(20, 30):
        x = 452 + 6 * k
        reports.append(tracker.process(synthetic_grab([(x, 384, 9, 4), (452 + 6 * 20 + 30, 392, 9, 4)], rng), gimbal))
        truth.append(x - 512.0)
    return reports, truth


def test_a_vehicle_seen_beside_the_target_and_merged_with_it_does_not_pull_the_track() -> None:
    # Seen apart in the first frames, then one blob of both: by default its centroid, between the two, is the report
    # and updates the filter (9 px behind the target); with merges recognised the report is the prediction, on the
    # target, through the merged frames, and the track keeps the target's size.
    reports, truth = _past_a_parked_vehicle(TrackerConfig())
    merged_frames = range(2, 5)
    assert max(abs(reports[i].detection.centroid_px[0] - truth[i]) for i in merged_frames) > 5.0
    reports, truth = _past_a_parked_vehicle(TrackerConfig(merge_area_ratio=1.6))
    assert all(r.state == TrackerState.TRACKING for r in reports)
    for i in merged_frames:
        assert abs(reports[i].detection.centroid_px[0] - truth[i]) < 0.5, i
        assert reports[i].detection.area_px == pytest.approx(144.0, rel=0.05)  # the target's, not the pair's


def test_a_blob_that_grows_with_no_vehicle_beside_it_is_the_target() -> None:
    # No neighbour was seen: a blob twice the predicted area (a target that grew, blur) updates the track as before.
    cfg = TrackerConfig(merge_area_ratio=1.6)
    for config in (cfg, TrackerConfig()):
        tracker, gimbal, rng = _crossing_track(config, 8)
        report = tracker.process(synthetic_grab([(452 + 6 * 20, 384, 13, 6)], rng), gimbal)
        assert report.state == TrackerState.TRACKING
        assert report.detection.area_px > 1.6 * 144.0
        assert tracker._track.merged == 0
    with pytest.raises(ValueError, match="merge_area_ratio"):
        TrackerConfig(merge_area_ratio=1.0)


def test_the_tracker_module_cannot_reach_the_truth() -> None:
    # What it imports: pixels arrive through a FrameGrabber; nothing that knows the scene is in reach.
    source = Path(__file__).resolve().parent.parent / "sim_bridge" / "tracker.py"
    imported = set()
    for node in ast.walk(ast.parse(source.read_text())):
        if isinstance(node, ast.ImportFrom):
            imported |= {f"{node.module}.{a.name}" for a in node.names}
        elif isinstance(node, ast.Import):
            imported |= {a.name for a in node.names}
    allowed = {"sim_bridge.recognizer.Recognizer", "sim_bridge.render.BINNINGS", "sim_bridge.render.PixelRegion"}
    assert {name for name in imported if name.startswith("sim_bridge.")} <= allowed
    assert not any(m in name for name in imported for m in ("simulator", "target", "camera.", "flight"))


def test_the_camera_state_is_the_trackers_report_not_the_projection(tmp_path) -> None:
    # A camera whose pixels show bare ground: the target projects into the image (truth), the camera state says no.
    sim = Simulator(CFG, output_dir=tmp_path)
    truth = sim.reset(seed=3)
    assert truth.in_image and sim.camera_state().target_valid
    bare_ground = Camera(CAM)
    bare_ground.expose(standoff_view(CFG, 50.0, aim_offset_deg=(0.0, 8.0)), (0, 0))
    sim.camera.capture = bare_ground.capture
    for _ in range(3):
        truth = sim.step(truth.gimbal_state)
    assert truth.in_image
    assert not sim.camera_state().target_valid and not truth.tracked
    assert sim.camera_state().tracker_state == TrackerState.COASTING


def test_the_truth_fed_bound_keeps_the_true_target_centred_at_full_zoom(tmp_path) -> None:
    from sim_bridge.bound import truth_pointing

    sim = Simulator(CFG.with_overrides(target={"motion": "s_curve"}), output_dir=tmp_path)
    truth = sim.reset(seed=4)
    cle = []
    for _ in range(120):
        truth = sim.step(truth_pointing(sim))
        cle.append(truth.cle_px)
    assert truth.gimbal_state[3] == pytest.approx(CAM.zoom_max, rel=1e-3)  # it zoomed in at the lens's rate
    # pointing at the truth, through the plant's lag: the target's image centre stays within a few pixels at 400x
    assert np.median(cle[60:]) < 10.0 and truth.tracked


def test_the_bound_without_the_vibration_points_as_the_encoders_see(tmp_path) -> None:
    """Without the vibration it does not know, the bound's line of sight is the clairvoyant one plus the vibration;
    without a `uav` disturbance the two are the same."""
    from sim_bridge.bound import truth_pointing

    for disturbance, differs in (("none", False), ("uav", True)):
        sim = Simulator(CFG.with_overrides(target={"disturbance": disturbance}), output_dir=tmp_path)
        truth = sim.reset(seed=4)
        gaps = []
        for _ in range(30):
            knows, blind = sim.next_line_of_sight(True), sim.next_line_of_sight(False)
            gaps.append(blind[0] - knows[0])
            assert blind[0] - knows[0] == pytest.approx(sim._vib[0, 0], abs=1e-9)
            truth = sim.step(truth_pointing(sim, knows_vibration=False))
        assert (max(map(abs, gaps)) > 0.01) == differs
    assert truth.gimbal_state[3] == pytest.approx(CAM.zoom_max, rel=1e-3)


def test_the_detectors_median_is_numpys_bit_for_bit():
    from sim_bridge.tracker import _median_f32

    rng = np.random.default_rng(3)
    samples = [
        np.array([2.0, -1.0, 7.0], np.float32),
        np.array([-0.0, -0.0], np.float32),
        np.array([-0.0], np.float32),
        np.array([1.0, 3.0, 2.0, 5.0], np.float32),
    ]
    samples += [
        np.round(rng.normal(0.0, s, int(n))).astype(np.float32)
        for n, s in zip(rng.integers(1, 2000, 200), rng.uniform(0.01, 50.0, 200))
    ]  # ties and signed zeros
    for values in samples:
        assert _median_f32(values).tobytes() == np.median(values).tobytes(), values
    assert _median_f32(np.array([1.0, 3.0, 2.0, 5.0], np.float32)) == np.float32(2.5)  # the two middle values' mean
