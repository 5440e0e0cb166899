"""`clusterslam bench slam` prints its figures and writes them to DIR/report.json."""

import json
import subprocess
import sys


def test_bench_slam_writes_its_figures(tmp_path):
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "orchestrator.cli",
            "bench",
            "slam",
            "--scans",
            "40",
            "--world-sim-s",
            "0.5",
            "--out",
            str(tmp_path),
        ],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert proc.returncode == 0, proc.stderr
    rep = json.loads((tmp_path / "report.json").read_text())
    for world in ("area1", "area2"):
        f = rep["slam"][world]
        assert f["scans"] == 40 and f["beams"] == 181
        assert f["slam_scans_per_cpu_s"] > 0 and f["map_cells"] > 0
        assert f"slam {world}: 40 recorded scans" in proc.stdout
    assert set(rep["world_sim_per_wall"]) == {"2", "8", "16"}
    assert all(w["sim_per_wall"] > 0 for w in rep["world_sim_per_wall"].values())
