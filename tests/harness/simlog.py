"""A CARMEN log recorded from the simulator, for replay tests: a real file with known truth.

The robot drives a fixed arc in area1; each tick becomes one FLASER line whose two poses are
the true pose (so the log reads like a SLAM-corrected log: replay it with
``poses_are_reference``), with timestamps ``t0 + 0.1 * tick``."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from worldsim.floorplan import load_world
from worldsim.params import WorldParams
from worldsim.world import World

T0 = 1_134_864_629.5  # s, a Unix-time start like the raw MIT log's


def record_log(path: Path, ticks: int, seed: int = 0, command=(0.35, 0.25)) -> np.ndarray:
    """Write ``ticks`` FLASER lines to ``path``; returns the true poses [ticks, 3] (world)."""
    world = World(load_world("area1"), ["r1"], WorldParams(), np.random.default_rng(seed))
    range_max = world.params.laser.range_max_m
    lines, poses = (
        [
            "# recorded from the clusterslam simulator",
            f"PARAM robot_front_laser_max {range_max:g} {T0:.6f} sim {T0:.6f}",
        ],
        [],
    )
    for k in range(ticks):
        out = world.step({"r1": command if k % 80 < 60 else (0.0, 0.6)})
        pose = out.truth.poses[0]
        ranges = " ".join(f"{r:.3f}" for r in out.scans["r1"].ranges)
        p = " ".join(f"{v:.6f}" for v in pose)
        t = T0 + out.stamp
        lines.append(f"FLASER {len(out.scans['r1'].ranges)} {ranges} {p} {p} {t:.6f} sim {t:.6f}")
        poses.append(pose)
    path.write_text("\n".join(lines) + "\n")
    return np.array(poses)
