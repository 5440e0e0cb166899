"""`bench slam-accuracy` on the SLAM benchmark: raw bags beside their relations, replayed and
scored on those relations, with the skipped messages counted and the scan check run."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from orchestrator.bench.slam_accuracy import benchmark_logs
from protocol.se2 import between, compose
from tests.harness.benchmark_excerpt import SHARED_BENCHMARK, bag_excerpt

FIGURES = {
    "trans_error_mean_m",
    "trans_error_std_m",
    "rot_error_mean_deg",
    "rot_error_std_deg",
    "relations",
    "realtime_factor",
    "max_rss_mb",
    "skipped_messages",
    "scan_check_trans_error_mean_m",
    "odometry_scan_check_trans_error_mean_m",
    "cartographer",
}


def _bench(*args) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "orchestrator.cli", "bench", "slam-accuracy", *args],
        capture_output=True,
        text=True,
        timeout=600,
    )


def _write_relations(path: Path, t_s: np.ndarray, poses: np.ndarray, step: int = 10) -> int:
    """Kuemmerle relations (t1 t2 x y z roll pitch yaw) between every step-th pose."""
    lines = []
    for i in range(0, len(poses) - step, step):
        d = between(poses[i], poses[i + step])
        lines.append(f"{t_s[i]:.6f} {t_s[i + step]:.6f} {d[0]:.6f} {d[1]:.6f} 0 0 0 {d[2]:.6f}")
    path.write_text("\n".join(lines) + "\n")
    return len(lines)


def test_bags_pair_with_their_relations_by_name(tmp_path):
    for name in ("a.bag", "a.relations", "b.orig.bag", "b.relations", "c.bag", "d.relations"):
        (tmp_path / name).touch()
    assert benchmark_logs(tmp_path) == {
        "a": (tmp_path / "a.bag", tmp_path / "a.relations"),
        "b": (tmp_path / "b.orig.bag", tmp_path / "b.relations"),
    }


@pytest.mark.integration
def test_the_bench_scores_a_bag_on_its_relations_and_counts_a_skipped_scan(tmp_path):
    from tests.harness.simbag import T_BASE_LASER, record_bag, scan_times

    def past_the_odometry(fields):  # as intel's last scan: 8 ms after the last odometry
        fields["header"].stamp.nanosec += 8_000_000
        return fields

    folder = tmp_path / "benchmark"
    folder.mkdir()
    # named intel so that the table carries Cartographer's published figures
    truth = record_bag(folder / "intel.orig.bag", 100, tamper={("/scan", 99): past_the_odometry})
    count = _write_relations(folder / "intel.relations", scan_times(99), compose(truth[:99], T_BASE_LASER))
    record_bag(folder / "unscored.bag", 5)  # no relations: not part of the benchmark
    out = tmp_path / "out"
    proc = _bench("--benchmark", str(folder), "--benchmark-only", "--out", str(out))
    assert proc.returncode == 0, proc.stderr[-3000:]
    rep = json.loads((out / "report.json").read_text())
    assert rep["logs"] == {} and set(rep["benchmark"]) == {"intel"}
    r = rep["benchmark"]["intel"]
    assert FIGURES <= set(r)
    assert r["relations"] == count and r["relations_missing"] == 0
    assert r["trans_error_mean_m"] < 0.05 and r["rot_error_mean_deg"] < 1.0, r
    assert r["skipped_messages"] == 1 and "/scan message 99" in r["skip_reasons"][0]
    assert r["realtime_factor"] > 0 and r["max_rss_mb"] > 0
    # the odometry is exact here: it and the estimate agree with the scans
    assert r["scan_relations"] > 80 and r["odometry_scan_check_trans_error_mean_m"] < 0.02, r
    assert r["scan_check_trans_error_mean_m"] < 0.05, r
    assert r["cartographer"] == rep["published_cartographer"]["intel"]
    row = next(line for line in (out / "table.md").read_text().splitlines() if line.startswith("| intel |"))
    assert f"| intel | {count} | {r['trans_error_mean_m']:.4f} +- " in row
    assert "0.0229 +- 0.0239 m, 0.453 +- 1.335 deg" in row and row.endswith(" |")


def test_a_missing_benchmark_with_nothing_else_to_run_is_one_line(tmp_path):
    proc = _bench("--benchmark", str(tmp_path / "nowhere"), "--benchmark-only", "--out", str(tmp_path / "o"))
    assert proc.returncode == 2 and "Traceback" not in proc.stderr
    assert proc.stderr.strip().splitlines() == [
        f"clusterslam bench slam-accuracy: error: no benchmark bags: {tmp_path / 'nowhere'} holds no "
        "NAME.bag or NAME.orig.bag with a NAME.relations"
    ]


@pytest.mark.integration
@pytest.mark.skipif(
    not SHARED_BENCHMARK.is_dir(), reason=f"the shared benchmark bags are absent ({SHARED_BENCHMARK})"
)
def test_the_bench_scores_an_excerpt_of_each_shared_bag(tmp_path):
    folder = tmp_path / "benchmark"
    folder.mkdir()
    # intel's relations begin 40 s into its log
    counts = {
        name: bag_excerpt(name, seconds, folder) for name, seconds in (("intel", 120.0), ("mit-csail", 60.0))
    }
    out = tmp_path / "out"
    proc = _bench("--benchmark", str(folder), "--benchmark-only", "--out", str(out))
    assert proc.returncode == 0, proc.stderr[-3000:]
    rep = json.loads((out / "report.json").read_text())
    table = (out / "table.md").read_text()
    for name, count in counts.items():
        r = rep["benchmark"][name]
        assert count > 20 and r["relations"] == count and r["relations_missing"] == 0, r
        # a minute or two of indoor log: centimetres, as the whole logs score
        assert r["trans_error_mean_m"] < 0.1 and r["rot_error_mean_deg"] < 2.0, r
        assert r["scan_relations"] > 0 and r["scan_check_trans_error_mean_m"] is not None
        assert f"| {name} | {count} | {r['trans_error_mean_m']:.4f} +- " in table


@pytest.mark.integration
def test_without_benchmark_bags_the_bench_goes_on_with_the_logs(tmp_path):
    excerpts = Path(__file__).resolve().parents[2] / "data" / "carmen"
    (tmp_path / "mit-csail").mkdir()
    (tmp_path / "mit-csail" / "mit-csail.clf").symlink_to(excerpts / "mit_csail_raw_excerpt.clf")
    (tmp_path / "mit-csail" / "csail-corrected.log.gz").symlink_to(
        excerpts / "csail_corrected_excerpt.log.gz"
    )
    out = tmp_path / "out"
    proc = _bench(
        "--data",
        str(tmp_path),
        "--logs",
        "mit-csail",
        "--benchmark",
        str(tmp_path / "nowhere"),
        "--out",
        str(out),
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert f"no benchmark bags: {tmp_path / 'nowhere'} holds no" in proc.stderr.splitlines()[0]
    rep = json.loads((out / "report.json").read_text())
    assert set(rep["logs"]) == {"mit-csail"} and rep["benchmark"] == {}
    assert "benchmark log" not in (out / "table.md").read_text()
