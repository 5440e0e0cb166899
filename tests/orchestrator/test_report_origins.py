"""The frames a restarted robot is scored in (orchestrator.report): each start its own."""

import threading
from types import SimpleNamespace

import numpy as np

from orchestrator.report import map_origin, odom_origin
from protocol.se2 import compose


def _frame(seq, pose, odom_origin_):
    return SimpleNamespace(
        seq=seq,
        stamp=0.1 * seq,
        robots=("r1",),
        poses=np.array([pose], float),
        odom_origins=np.array([odom_origin_], float),
    )


def test_a_merge_before_a_restart_is_scored_in_the_first_start_s_frames_and_one_after_in_the_new():
    first, second = (1.0, 2.0, 0.0), (5.0, 6.0, 1.0)  # the odometry frames of the two starts
    observer = SimpleNamespace(
        lock=threading.Lock(),
        truth={
            1: _frame(1, first, first),
            300: _frame(300, compose(np.array(second), (0.2, 0.0, 0.0)), second),
        },
        starts={"r1": [(11, 1, 0.1, (0.0, 0.0, 0.0)), (12, 300, 30.0, (0.2, 0.0, 0.0))]},
    )
    assert np.allclose(odom_origin(observer, "r1", stamp=10.0), first)  # before the restart
    assert np.allclose(odom_origin(observer, "r1"), second)  # the latest start's, fresh odometry
    assert np.allclose(map_origin(observer, "r1", stamp=10.0), first)
    assert np.allclose(map_origin(observer, "r1"), second)  # where it put its first scan: 0.2 m on
