"""How fast the world runs: ``World.step`` plus encoding every message, in-process, no zenoh.

The robots follow a fixed, seeded wander (forward at mapping speed, slowly varying turn
rate, reversing briefly every 15 s) so that they sweep the building, meet walls and each
other. The figure that matters is ``sim_per_wall``: simulated seconds per wall-clock second
(> 1 is faster than real time).
"""

from __future__ import annotations

import math
import time

import numpy as np

from protocol import codec
from worldsim.floorplan import load_world
from worldsim.params import WorldParams
from worldsim.world import World


def wander_commands(robot_ids, sim_time: float, phases: np.ndarray) -> dict:
    """Deterministic commands {id: (v m/s, w rad/s)} at ``sim_time`` for a benchmark drive."""
    reverse = (sim_time % 15.0) > 13.5
    return {
        rid: (-0.3 if reverse else 0.5, 0.8 * math.sin(0.3 * sim_time + phases[i]))
        for i, rid in enumerate(robot_ids)
    }


def bench_world(n_robots: int, sim_seconds: float, seed: int, world: str, params: WorldParams) -> dict:
    """Time ``sim_seconds`` of ``n_robots`` in ``world``; returns the figures as a dict."""
    ids = [f"r{i}" for i in range(1, n_robots + 1)]
    rng = np.random.default_rng(seed)
    w = World(load_world(world), ids, params, rng)
    phases = rng.uniform(0.0, 2.0 * math.pi, n_robots)
    ticks = max(1, int(round(sim_seconds / w.params.tick_s)))
    payload_bytes = 0
    cpu0, t0 = time.process_time(), time.perf_counter()
    for _ in range(ticks):
        out = w.step(wander_commands(ids, w.sim_time, phases))
        for msgs in (out.scans, out.odometry, out.peers, out.links):
            payload_bytes += sum(len(codec.encode(m)) for m in msgs.values())
        payload_bytes += len(codec.encode(out.truth))
    wall, cpu = time.perf_counter() - t0, time.process_time() - cpu0
    return {
        "world": world,
        "robots": n_robots,
        "ticks": ticks,
        "sim_seconds": w.sim_time,
        "wall_seconds": wall,
        "cpu_seconds": cpu,
        "ms_per_tick": 1e3 * wall / ticks,
        "sim_per_wall": w.sim_time / wall,
        "bytes_per_sim_second": payload_bytes / w.sim_time,
    }
