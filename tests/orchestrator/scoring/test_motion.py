"""A robot's motion from its true poses: distance driven, idle windows."""

import math

import numpy as np
import pytest

from orchestrator.scoring.motion import idle_windows, path_length_m

TICK_S = 0.1


def _track(segments):
    """Poses at 10 Hz from (duration s, speed m/s along x, turn rate rad/s) segments."""
    t, poses, pose = [0.0], [(0.0, 0.0, 0.0)], np.zeros(3)
    for duration_s, speed_mps, turn_radps in segments:
        for _ in range(round(duration_s / TICK_S)):
            pose = pose + (speed_mps * TICK_S, 0.0, turn_radps * TICK_S)
            t.append(t[-1] + TICK_S)
            poses.append(tuple(pose))
    return np.array(t), np.array(poses)


def _idle(t, poses, until_s=math.inf):
    return idle_windows(t, poses, until_s, min_window_s=5.0, still_m=0.02, still_rad=0.02)


def test_path_length_is_the_polyline_through_the_positions():
    poses = np.array([(0, 0, 0), (3, 4, 1.0), (3, 4, 2.0), (3, 0, 0)], float)
    assert path_length_m(poses) == pytest.approx(9.0)
    assert path_length_m(poses[:1]) == 0.0 and path_length_m(np.zeros((0, 3))) == 0.0


def test_a_robot_that_drives_and_turns_is_never_idle():
    t, poses = _track([(10, 0.5, 0.0), (8, 0.0, 0.8), (10, 0.3, 0.0)])
    assert _idle(t, poses) == []


def test_standing_still_longer_than_the_window_is_idle_and_a_short_stop_is_not():
    t, poses = _track([(4, 0.5, 0.0), (4.5, 0.0, 0.0), (4, 0.5, 0.0), (12, 0.0, 0.0), (3, 0.5, 0.0)])
    (window,) = _idle(t, poses)
    assert window[0] == pytest.approx(12.5) and window[1] == pytest.approx(24.5)


def test_turning_on_the_spot_is_not_idle():
    t, poses = _track([(2, 0.5, 0.0), (20, 0.0, 0.5)])
    assert _idle(t, poses) == []


def test_creeping_below_the_bound_per_tick_adds_up_to_motion():
    t, poses = _track([(30, 0.01, 0.0)])  # 1 mm a tick, 2 cm in 2 s
    assert _idle(t, poses) == []


def test_only_the_time_before_until_counts():
    t, poses = _track([(2, 0.5, 0.0), (30, 0.0, 0.0)])
    (window,) = _idle(t, poses, until_s=20.05)
    assert window == pytest.approx((2.0, 20.0))  # the last pose before until_s
    assert _idle(t, poses, until_s=6.0) == []  # 4 s of it before 6 s
    assert _idle(t, poses, until_s=1.0) == []


def test_a_heading_across_pi_is_one_heading():
    t = np.arange(100) * TICK_S
    poses = np.column_stack(
        [np.ones(100), np.ones(100), np.where(np.arange(100) % 2, math.pi - 1e-3, -math.pi)]
    )
    assert _idle(t, poses) == [(0.0, pytest.approx(9.9))]
