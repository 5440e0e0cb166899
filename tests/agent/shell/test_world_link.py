"""Following the world's ticks: the window within a world, and a new world's odometry and
clock carried on from the last tick taken."""

import math

import numpy as np
import pytest

from agent.shell.world_link import WorldLink, follow_tick

WINDOW = 100


def _take(link, epoch, seq, stamp, odom=(0.0, 0.0, 0.0)):
    tick = follow_tick(link, epoch, seq, stamp, odom, WINDOW)
    assert tick.kind == "take", tick.kind
    return tick


def test_the_first_tick_is_taken_as_it_is():
    tick = _take(WorldLink(), 7, 5, 0.5, (1.0, 2.0, 0.3))
    assert tick.odom == (1.0, 2.0, 0.3) and tick.stamp_s == 0.5 and tick.skipped == 0
    assert not tick.new_world and tick.link.epoch == 7 and tick.link.last_seq == 5


def test_within_a_world_repeats_earlier_ticks_and_jumps_past_the_window_are_refused():
    link = _take(WorldLink(), 7, 5, 0.5).link
    assert follow_tick(link, 7, 5, 0.5, (0, 0, 0), WINDOW).kind == "repeat"
    assert follow_tick(link, 7, 4, 0.4, (0, 0, 0), WINDOW).kind == "stale"
    assert follow_tick(link, 7, 5 + WINDOW + 1, 99.0, (0, 0, 0), WINDOW).kind == "beyond"
    far = _take(link, 7, 5 + WINDOW, 10.5)
    assert far.skipped == WINDOW - 1


def test_a_new_world_goes_on_from_the_last_pose_and_time_and_retires_the_old_one():
    link = _take(WorldLink(), 7, 1, 0.1, (0.0, 0.0, 0.0)).link
    link = _take(link, 7, 2, 0.2, (1.0, 0.5, 0.4)).link
    # a restarted world: ticks from 1 again, its clock from 0.1, its odometry from its origin
    tick = _take(link, 9, 1, 0.1, (0.0, 0.0, 0.0))
    assert tick.new_world and tick.skipped == 0
    np.testing.assert_allclose(tick.odom, (1.0, 0.5, 0.4), atol=1e-12)
    assert tick.stamp_s == pytest.approx(0.3)  # one step of the clock after the last
    after = _take(tick.link, 9, 2, 0.2, (0.1, 0.0, 0.0))  # 0.1 m ahead in the new world's frame
    np.testing.assert_allclose(
        after.odom, (1.0 + 0.1 * math.cos(0.4), 0.5 + 0.1 * math.sin(0.4), 0.4), atol=1e-12
    )
    assert after.stamp_s == pytest.approx(0.4)
    # a late message of the old world is stale, and so is a jump back to it
    assert follow_tick(after.link, 7, 3, 0.3, (0, 0, 0), WINDOW).kind == "stale"


def test_a_new_world_whose_clock_goes_on_keeps_it():
    link = _take(WorldLink(), 7, 1, 5.0).link
    link = _take(link, 7, 2, 5.1).link
    tick = _take(link, 9, 3, 5.2)
    assert tick.new_world and tick.stamp_s == 5.2 and tick.link.last_seq == 3
