"""`clusterslam replay`: a CARMEN log played to real agent processes over zenoh on loopback."""

import json
import math
import subprocess
import sys

import numpy as np
import pytest

from orchestrator.scoring.merges import is_false_merge
from orchestrator.scoring.params import ScoringParams
from tests.harness.benchmark_excerpt import SHARED_BENCHMARK, bag_excerpt
from tests.harness.simlog import T0, record_log

pytestmark = pytest.mark.integration
# the excerpt of a shared benchmark bag replayed as two robots: its segments overlap
EXCERPT_LOG, EXCERPT_START_S, EXCERPT_S = "intel", 40.0, 600.0


def _replay(*args, timeout=600):
    return subprocess.run(
        [sys.executable, "-m", "orchestrator.cli", "replay", *args],
        capture_output=True,
        text=True,
        timeout=timeout,
    )


def test_two_robots_replay_a_log_and_are_scored_against_its_reference(tmp_path):
    log = tmp_path / "sim.log"
    truth = record_log(log, 160)
    out = tmp_path / "run"
    proc = _replay(
        str(log),
        "--poses-are-reference",
        "--robots",
        "2",
        "--lockstep",
        "--mode",
        "single",
        "--out",
        str(out),
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    rep = json.loads((out / "report.json").read_text())
    assert rep["stop_reason"] == "end of the log"
    assert "SYNTHESIZED" in rep["replay"]["source"]
    for rid in ("r1", "r2"):
        p = rep["per_robot"][rid]
        assert p["scans_processed"] == 80 and p["final_state"] == "driven"
        rel = p["relations"]
        assert rel["count"] >= 70 and rel["missing"] == 0
        assert rel["trans_error_mean_m"] < 0.05, rel  # SLAM on the log's real scans
        assert p["ate_rmse_m"] < 0.15, p
        assert p["estimate"] == "final" and p["relations_online"]["count"] == rel["count"]
    est = np.loadtxt(out / "trajectories" / "r2.tum")  # the final trajectory the robot sent
    online = np.loadtxt(out / "trajectories" / "r2.online.tum")
    ref = np.loadtxt(out / "trajectories" / "r2.reference.tum")
    np.testing.assert_allclose(est[:, 0], T0 + 0.1 * np.arange(81, 161), atol=1e-4)  # the log's clock
    np.testing.assert_allclose(online[:, 0], est[:, 0])
    np.testing.assert_allclose(online[-1, 1:3], est[-1, 1:3], atol=1e-6)  # now is believed the same
    np.testing.assert_allclose(ref[:, 1:3], truth[80:, :2], atol=1e-4)
    assert (out / "maps" / "r1.pgm").stat().st_size > 0


def test_a_malformed_log_is_one_line_naming_the_line(tmp_path):
    log = tmp_path / "bad.log"
    record_log(log, 5)
    lines = log.read_text().splitlines()
    lines[4] = lines[4].replace("FLASER 181 ", "FLASER 181 nan ", 1)
    log.write_text("\n".join(lines) + "\n")
    proc = _replay(str(log), "--poses-are-reference", "--out", str(tmp_path / "run"), timeout=60)
    assert proc.returncode == 2
    err = proc.stderr.strip().splitlines()
    assert len(err) == 1 and "bad.log:5:" in err[0], proc.stderr
    assert not (tmp_path / "run" / "report.json").exists()


def test_a_missing_log_is_one_line(tmp_path):
    proc = _replay(str(tmp_path / "nope.log"), timeout=60)
    assert proc.returncode == 2 and "nope.log" in proc.stderr and len(proc.stderr.strip().splitlines()) == 1


def _relations_file(path, truth, step=10):
    """Kuemmerle relations (t1 t2 x y z roll pitch yaw) between every step-th true pose."""
    from protocol.se2 import between

    lines = []
    for i in range(0, len(truth) - step, step):
        d = between(truth[i], truth[i + step])
        lines.append(
            f"{T0 + 0.1 * (i + 1):.6f} {T0 + 0.1 * (i + 1 + step):.6f} {d[0]:.6f} {d[1]:.6f} 0 0 0 {d[2]:.6f}"
        )
    path.write_text("# relations\n" + "\n".join(lines) + "\n")
    return len(lines)


def test_a_relations_file_is_what_the_replay_is_scored_on(tmp_path):
    log = tmp_path / "sim.log"
    truth = record_log(log, 100)
    count = _relations_file(tmp_path / "sim.relations", truth)
    out = tmp_path / "run"
    proc = _replay(
        str(log), "--poses-are-reference", "--relations", str(tmp_path / "sim.relations"), "--out", str(out)
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    rel = json.loads((out / "report.json").read_text())["per_robot"]["r1"]["relations"]
    assert rel["count"] == count and rel["missing"] == 0 and rel["relations"].endswith("sim.relations")
    assert rel["trans_error_mean_m"] < 0.05
    (tmp_path / "bad.relations").write_text("1.0 2.0 0.5 0 0 0 0\n")
    proc = _replay(
        str(log),
        "--poses-are-reference",
        "--relations",
        str(tmp_path / "bad.relations"),
        "--out",
        str(tmp_path / "run2"),
        timeout=60,
    )
    assert proc.returncode == 2 and "bad.relations:1:" in proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1, proc.stderr


def test_a_ros_bag_replays_to_real_agents_with_its_stamps_and_geometry(tmp_path):
    from protocol.se2 import compose
    from tests.harness.simbag import T_BASE_LASER, record_bag, scan_times

    bag = tmp_path / "sim.bag"
    truth = record_bag(bag, 100)
    out = tmp_path / "run"
    proc = _replay(str(bag), "--lockstep", "--out", str(out))
    assert proc.returncode == 0, proc.stderr[-3000:]
    rep = json.loads((out / "report.json").read_text())
    assert rep["stop_reason"] == "end of the log"
    assert "scans /scan (100)" in rep["replay"]["source"] and "base_link -> laser" in rep["replay"]["source"]
    p = rep["per_robot"]["r1"]
    assert p["scans_processed"] == 100 and p["final_state"] == "driven"
    # the odometry is exact here: scored against it, the SLAM on four interleaved geometries
    assert p["relations"]["trans_error_mean_m"] < 0.05, p["relations"]
    est = np.loadtxt(out / "trajectories" / "r1.tum")
    np.testing.assert_allclose(est[:, 0], scan_times(100), atol=1e-5)  # the scans' header stamps
    ref = np.loadtxt(out / "trajectories" / "r1.reference.tum")
    np.testing.assert_allclose(ref[:, 1:3], compose(truth, T_BASE_LASER)[:, :2], atol=1e-4)


def test_a_malformed_bag_is_one_line_naming_topic_and_message(tmp_path):
    from tests.harness.simbag import record_bag

    def nan_pose(fields):
        fields["pose"].pose.position.y = float("nan")
        return fields

    bag = tmp_path / "bad.bag"
    record_bag(bag, 10, tamper={("/odom", 3): nan_pose})
    proc = _replay(str(bag), "--out", str(tmp_path / "run"), timeout=60)
    assert proc.returncode == 2
    err = proc.stderr.strip().splitlines()
    assert len(err) == 1 and "bad.bag: /odom message 3: pose not finite" in err[0], proc.stderr
    proc = _replay(str(bag), "--on-error", "skip", "--out", str(tmp_path / "run2"), timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "1 bad lines or messages skipped" in (tmp_path / "run2" / "logs" / "world.log").read_text()


@pytest.fixture(scope="module")
def benchmark_excerpt_run(tmp_path_factory):
    """The excerpt of a shared benchmark bag replayed as two robots merging in global mode:
    its report, the bench's figures of it and the goal."""
    if not SHARED_BENCHMARK.is_dir():
        pytest.skip(f"the shared benchmark bags are absent ({SHARED_BENCHMARK})")
    from orchestrator.bench.merge_replays import benchmark_merge_figures
    from orchestrator.bench.params import BenchmarkMergeParams
    from orchestrator.scoring.relations import read_relations

    folder = tmp_path_factory.mktemp("benchmark-excerpt")
    count = bag_excerpt(EXCERPT_LOG, EXCERPT_S, folder, start_s=EXCERPT_START_S)
    goal = BenchmarkMergeParams()
    out = folder / "run"
    proc = _replay(
        str(folder / f"{EXCERPT_LOG}.orig.bag"),
        "--relations",
        str(folder / f"{EXCERPT_LOG}.relations"),
        "--robots",
        "2",
        "--mode",
        "global",
        "--lockstep",
        "--radio-range",
        str(goal.radio_range_m),
        "--on-error",
        "skip",
        "--out",
        str(out),
        timeout=300,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    rep = json.loads((out / "report.json").read_text())
    relations = read_relations(folder / f"{EXCERPT_LOG}.relations")
    return count, rep, benchmark_merge_figures(rep, out, relations, goal), goal


def test_an_excerpt_of_a_benchmark_bag_merges_and_no_wrong_merge_stands(benchmark_excerpt_run):
    count, rep, figures, goal = benchmark_excerpt_run
    assert count > 100 and "relations solved as a pose graph" in rep["replay"]["source"]
    # r2 is placed in r1's frame by the relations between their segments
    assert "relations between them" in rep["per_robot"]["r2"]["T_world_map_from"]
    assert figures["committed"] >= 1 and figures["decision_cpu_max_s"] < goal.goal_decision_cpu_s, figures
    # A merge is judged where the two maps meet, on the relations between the segments (the
    # goal's ruler; at b's origin the lever arm also counts the bend of r1's own map, fit to
    # the reference at 0.56 m rmse here). A merge committed beyond the false-merge bound there
    # does not stand as committed: its ends' rechecks undo it or re-align it to within the
    # bound. No standing merge (for two robots: r2's view of its place in r1's frame) is beyond it.
    bound = ScoringParams()
    standing = [c for c in figures["merge_errors"] if c["standing"]]
    assert all(c["at_overlap"] is not None for c in standing), figures
    assert not any(
        is_false_merge(c["at_overlap"]["error_m"], math.radians(c["at_overlap"]["error_deg"]), bound)
        for c in standing
    ), figures
    # the report judges its merges and views there too
    assert {e["ruler"] for e in rep["merges"]["edges"]} == {"overlap"}, rep["merges"]["edges"]
    assert rep["clusters"]["false_views"] == [], rep["clusters"]["false_views"]


@pytest.mark.xfail(
    strict=True,
    reason="issue 18 item 4 not met: the merge, committed on maps their SLAM corrects later, "
    "0.43 m / 2.9 deg off where the maps meet, is re-aligned by the rechecks to 0.23 m / 1.3 deg "
    "there, not to the goal's 0.05 m / 0.5 deg (docs/benchmarks.md, 2026-12-25)",
)
def test_an_excerpt_of_a_benchmark_bag_ends_in_one_cluster_within_the_goal(benchmark_excerpt_run):
    _, _, figures, goal = benchmark_excerpt_run
    assert figures["one_cluster"] and figures["false_merges"] == 0, figures
    assert figures["merge_error_max_m"] <= goal.goal_error_m, figures["merge_errors"]
    assert figures["merge_error_max_deg"] <= goal.goal_error_deg, figures["merge_errors"]
