"""The tracking metrics (sim_bridge.metrics) against hand counts: per episode, and pooled over episodes."""

from __future__ import annotations

import numpy as np
import pytest

from kurl_msgs.config import PAPER_SIGNAL_LOSS
from sim_bridge import metrics


def test_recovery_is_judged_only_with_frames_after_the_loss():
    assert metrics.recovery_step(100, 20, 400) == 120
    assert metrics.recovery_step(100, 20, 120) is None  # the run ends as the signal returns
    assert metrics.recovery_step(-1, 20, 400) is None and metrics.recovery_step(100, 0, 400) is None


def test_ro_and_lost_frames_pool_over_episodes_like_their_per_episode_mean():
    tracked = np.ones((2, 10), dtype=bool)
    tracked[0, 6:] = False  # episode 0 loses the target for good at step 6
    tracked[1, 2] = False  # episode 1 for one frame, during the loss
    in_image = np.ones((2, 10), dtype=bool)
    in_image[0, 8:] = False  # it leaves the image two frames after the tracker lost it
    end = metrics.recovery_step(2, 3, 10)
    assert end == 5
    assert metrics.ro_percent(tracked, end) == pytest.approx(100 * 4 / 10)  # 4 of the 2 × 5 frames after the loss
    assert metrics.ro_percent(tracked[0], end) == pytest.approx(80.0)
    assert metrics.lost_frames_percent(tracked) == pytest.approx(100 * 5 / 20)
    assert metrics.lost_frames_percent(np.zeros(0, dtype=bool)) == 0.0
    np.testing.assert_array_equal(metrics.in_view_at_recovery(in_image, end), [True, True])
    one = metrics.episode_metrics(
        0, tracked[0], in_image[0], np.arange(10.0), np.zeros(10), np.full(10, 50.0), None, 2, 3
    )
    assert one.ro_percent == pytest.approx(80.0) and one.infov is True and one.lost_frames_percent == 40.0
    assert one.reacquired is True  # tracked at step 5, after the signal returned
    assert one.cle_px_median == pytest.approx(2.5)  # the CLE of the six tracked frames
    never = metrics.episode_metrics(
        1,
        np.r_[np.ones(2), np.zeros(8)].astype(bool),
        in_image[0],
        np.arange(10.0),
        np.zeros(10),
        np.full(10, 50.0),
        None,
        2,
        3,
    )
    assert never.reacquired is False and never.ro_percent == 100.0
    summary = metrics.summarise([one, never], np.arange(10.0))
    assert summary["never_reacquired_percent"] == 50.0 and summary["infov"] == 2


def test_cle_percentiles_and_the_first_step_with_p_above_the_level():
    assert metrics.cle_percentiles(np.arange(11.0)) == (5.0, 9.0)
    assert metrics.cle_percentiles(np.zeros(0)) == (None, None)
    assert metrics.first_step_reaching([0.1, 0.89, 0.9, 0.2]) == 2 and metrics.RECOGNISED_P == 0.9
    assert metrics.first_step_reaching([0.1, 0.5]) is None and metrics.first_step_reaching([]) is None
    assert metrics.first_step_reaching(np.array([0.2, 0.6]), level=0.5) == 1


def test_the_papers_signal_loss_ends_at_step_120():
    assert (PAPER_SIGNAL_LOSS.start_step, PAPER_SIGNAL_LOSS.steps) == (100, 20)
    assert PAPER_SIGNAL_LOSS.lost(119) and not PAPER_SIGNAL_LOSS.lost(120)
