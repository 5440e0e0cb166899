"""What a replan of the explorer costs with 0 to 7 cluster members, strategy minpos against
avoid (docs/running.md, "Exploration"), on a run's merged map:

    python3 docs/measure/explore_replan_cpu.py runs/area2-8r-seed1-.../maps/cluster-r1.yaml

The map (ROS map_server trinary PGM) is read as log-odds (free -2, occupied +2, unknown 0)
with its right half made unknown, so that frontiers remain; the robot and its members stand
on free cells drawn from a seeded generator. Each case calls ``explore_step`` from a fresh
state (so every call replans) ``--repeat`` times and prints the median process CPU time.
"""

from __future__ import annotations

import argparse
import math
import statistics
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from agent.core.explore.explorer import ExploreParams, ExplorerState, Peer, explore_step
from protocol.grid import GridGeometry


def _map(yaml_path: Path) -> tuple[np.ndarray, GridGeometry]:
    fields = dict(line.split(":", 1) for line in yaml_path.read_text().splitlines() if ":" in line)
    resolution = float(fields["resolution"])
    origin = [float(v) for v in fields["origin"].strip(" []").split(",")[:2]]
    raw = (yaml_path.parent / fields["image"].strip()).read_bytes()
    header = raw.split(maxsplit=4)  # P5, cols, rows, maxval, pixels
    cols, rows = int(header[1]), int(header[2])
    pixels = np.frombuffer(header[4][: rows * cols], np.uint8).reshape(rows, cols)[
        ::-1
    ]  # row 0 at y = origin
    logodds = np.zeros((rows, cols), np.float32)
    logodds[pixels == 254] = -2.0
    logodds[pixels == 0] = 2.0
    logodds[:, cols // 2 :] = 0.0
    return logodds, GridGeometry(resolution, origin[0], origin[1], rows, cols)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("map_yaml", type=Path)
    parser.add_argument("--repeat", type=int, default=15)
    parser.add_argument("--seed", type=int, default=1)
    args = parser.parse_args()
    logodds, geometry = _map(args.map_yaml)
    rows, cols = np.nonzero(logodds[:, : geometry.cols // 2] < -1.0)
    rng = np.random.default_rng(args.seed)
    picks = rng.choice(len(rows), 8, replace=False)
    places = geometry.center_of(rows[picks], cols[picks])
    angles = np.linspace(-math.pi / 2, math.pi / 2, 181)
    ranges = np.full(len(angles), 10.0)
    me = (float(places[0, 0]), float(places[0, 1]), 0.0)
    print(f"map {geometry.rows} x {geometry.cols} cells at {geometry.resolution} m")
    for strategy in ("avoid", "minpos"):
        params = replace(ExploreParams(), strategy=strategy)
        for members in (0, 1, 3, 7):
            peers = tuple(Peer(tuple(places[k]), None, k < 4) for k in range(1, members + 1))
            times = []
            for _ in range(args.repeat):
                state = ExplorerState(start_xy=me[:2], looked=True)
                c0 = time.process_time()
                explore_step(state, logodds, geometry, me, ranges, angles, 10.0, 1.0, params, (), peers)
                times.append(time.process_time() - c0)
            print(f"{strategy:6s} {members} members: {1e3 * statistics.median(times):6.1f} ms a replan")


if __name__ == "__main__":
    main()
