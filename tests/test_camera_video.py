"""`just hil --video`: camera.mp4 is H.264 of the stated size, one frame per step, and its overlay follows the
tracker's state; without --video nothing of the video is loaded."""

from __future__ import annotations

import csv
import json
import subprocess
import sys

import numpy as np
import pytest

from kurl_msgs.wire import TrackerState

PY = sys.executable
STEPS = 70
LOSS_START, LOSS_STEPS = 30, 25


def _badge_colour(frame: np.ndarray) -> np.ndarray:
    """The badge's colour: the median of its pixels (the state's name is written on it in black)."""
    from sim_bridge.camera_video import badge_region

    x0, y0, x1, y1 = badge_region(frame.shape[1])
    return np.median(frame[y0 + 2 : y1 - 1, x0 + 2 : x1 - 1].reshape(-1, 3), axis=0)


@pytest.mark.timeout(240)
def test_hil_video_is_h264_one_frame_per_step_and_shows_the_trackers_state(tmp_path):
    import cv2

    out = tmp_path / "run"
    run = subprocess.run(
        [PY, "-m", "sim_bridge.hil", "--video", "--controller", "kalman", "--episodes", "1", "--steps", str(STEPS),
         "--loss-start", str(LOSS_START), "--loss-steps", str(LOSS_STEPS), "--out", str(out), "--no-tlog", "--quiet"],
        capture_output=True, text=True, timeout=200,
    )  # fmt: skip
    assert run.returncode == 0, run.stdout + run.stderr
    video = json.loads((out / "summary.json").read_text())["video"]
    assert (video["codec"], video["width"], video["height"], video["frames"]) == ("h264", 512, 384, STEPS)
    assert video["seconds"] == STEPS / 10 and video["ms_per_frame_median"] > 0

    capture = cv2.VideoCapture(str(out / "camera.mp4"))
    assert capture.isOpened()
    fourcc = int(capture.get(cv2.CAP_PROP_FOURCC)).to_bytes(4, "little").decode().lower()
    assert fourcc in ("h264", "avc1")
    assert (capture.get(cv2.CAP_PROP_FRAME_WIDTH), capture.get(cv2.CAP_PROP_FRAME_HEIGHT)) == (512, 384)
    frames = []
    while True:
        ok, frame = capture.read()
        if not ok:
            break
        frames.append(frame)
    assert len(frames) == STEPS == int(capture.get(cv2.CAP_PROP_FRAME_COUNT))

    with open(out / "episodes.csv") as f:
        states = [TrackerState(int(row["tracker_state"])) for row in csv.DictReader(f)]
    tracking = [k for k, s in enumerate(states) if s == TrackerState.TRACKING and k < LOSS_START]
    searching = [k for k, s in enumerate(states) if s == TrackerState.SEARCHING]
    assert tracking and searching and all(LOSS_START <= k < LOSS_START + LOSS_STEPS for k in searching)
    for k in (tracking[-1], searching[0], searching[-1]):
        b, g, r = _badge_colour(frames[k])
        if states[k] == TrackerState.TRACKING:
            assert g > r + 60 and g > b + 60, (k, b, g, r)  # green
        else:
            assert r > g + 60 and r > b + 60, (k, b, g, r)  # red
    # the picture is the camera's: what it shows changes from step to step
    assert np.abs(frames[tracking[-1]].astype(int) - frames[0].astype(int)).mean() > 1.0


def test_without_video_the_run_loads_nothing_of_it():
    code = ("import sys, sim_bridge.__main__, sim_bridge.hil, sim_bridge.episodes; "
            "print(sorted(m for m in ('av', 'sim_bridge.camera_video') if m in sys.modules))")  # fmt: skip
    out = subprocess.run([PY, "-c", code], capture_output=True, text=True, timeout=60, check=True).stdout
    assert out.strip() == "[]"


def test_an_unusable_video_setting_is_refused_with_the_reason(tmp_path):
    from sim_bridge.camera_video import CameraVideo, VideoError

    with pytest.raises(VideoError, match="binning 3 must be one of"):
        CameraVideo(tmp_path / "x.mp4", 10.0, binning=3)
    with pytest.raises(VideoError, match="not an even size"):
        CameraVideo(tmp_path / "x.mp4", 10.0, binning=4, width_px=1000, height_px=750)
    from sim_bridge.hil import free_port

    bad = subprocess.run([PY, "-m", "sim_bridge", "--video", str(tmp_path), "--endpoint",
                          f"tcp/127.0.0.1:{free_port()}", "--mavlink-out", "none"],
                         capture_output=True, text=True, timeout=60)  # fmt: skip
    assert bad.returncode == 2 and f"cannot write {tmp_path}" in bad.stderr, bad.stderr
