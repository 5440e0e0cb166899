"""A run folder's committed merges scored at b's origin and where their robots met.

Re-scores a report.json from its trajectories (``orchestrator.scoring.merges.local_placement``
and ``meeting_error``, as the report does now): each merge as first committed, where its
robots met on the maps as they were then (the robots' online beliefs, ``R.online.tum``) and
on the final maps (``R.tum``), and on the final maps as the fleet carries the edge last
(``T_a_b_final``, where the report has it). Usage: ``python3 docs/measure/merge_at_meeting.py RUN_DIR
[WINDOW_S]``."""

import json
import math
import sys
from pathlib import Path

import numpy as np

from orchestrator.scoring.merges import local_placement, meeting_error
from protocol import se2


def tum_poses(path: Path):
    """(t [n], poses [n, 3]) of a TUM file (x y z qx qy qz qw: a turn about z)."""
    a = np.loadtxt(path, ndmin=2)
    return a[:, 0], np.column_stack([a[:, 1], a[:, 2], 2 * np.arctan2(a[:, 6], a[:, 7])])


def track(run: Path, robot: str, T_world_map, name: str):
    """(t, poses in the map frame, truth in the world) pose for pose of the trajectory file
    ``name`` ('tum' final, 'online.tum'), written in the world through T_world_map."""
    t, est_world = tum_poses(run / "trajectories" / f"{robot}.{name}")
    t_true, truth = tum_poses(run / "trajectories" / f"{robot}.truth.tum")
    truth_at = np.column_stack(
        [
            np.interp(t, t_true, truth[:, 0]),
            np.interp(t, t_true, truth[:, 1]),
            np.interp(t, t_true, np.unwrap(truth[:, 2])),
        ]
    )
    return t, se2.compose(se2.inverse(np.asarray(T_world_map, float))[None, :], est_world), truth_at


def main(run: Path, window_s: float) -> None:
    rep = json.loads((run / "report.json").read_text())
    tracks = {}
    for e in rep["merges"]["edges"]:
        a, b, stamp = e["a"], e["b"], e["stamp"]
        o_m, o_deg = e.get("origin_error_m", e["error_m"]), e.get("origin_error_deg", e["error_deg"])
        standing = "standing" if e["standing"] else "undone"
        line = f"{a}-{b} at {stamp:.1f} s ({standing}): at b's origin {o_m:.3f} m {o_deg:.2f} deg"
        committed = e.get("T_a_b_committed", e["T_a_b"])
        rulers = [("online.tum", "on the maps then", committed), ("tum", "on the final maps", committed)]
        if "T_a_b_final" in e:  # the edge as the fleet carries it at the end (reports since 4a958bb)
            rulers.append(("tum", "on the final maps as carried", e["T_a_b_final"]))
        for name, label, T_a_b in rulers:
            for r in (a, b):
                tracks.setdefault((r, name), track(run, r, rep["per_robot"][r]["T_world_map"], name))
            met_a, met_b = (local_placement(*tracks[(r, name)], stamp, window_s) for r in (a, b))
            if met_a is None or met_b is None:
                line += f"; {label}: no trajectory where they met"
                continue
            m, rad = meeting_error(T_a_b, met_a, met_b)
            line += f"; where they met {label} {m:.3f} m {math.degrees(rad):.2f} deg"
        print(line)


if __name__ == "__main__":
    main(Path(sys.argv[1]), float(sys.argv[2]) if len(sys.argv) > 2 else 15.0)
