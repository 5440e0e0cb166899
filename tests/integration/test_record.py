"""`clusterslam run --record FILE.mcap` on a real lockstep run: the file reads back with
mcap-ros2-support's decoder as the recorder says it wrote it, its maps are the run folder's,
recording changes nothing of the run, its scans replay through `clusterslam replay FILE.mcap`,
and a run ended by a signal leaves a finished file."""

import json
import signal
import subprocess
import sys
import time
from collections import defaultdict

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory
from PIL import Image

from orchestrator.outputs import trinary_image
from orchestrator.run import EXIT_COMPLETED, EXIT_INTERRUPTED, EXIT_NOT_COMPLETED

pytestmark = pytest.mark.integration

RUN = ["--robots", "2", "--seed", "1", "--lockstep", "--max-sim-time", "60", "--until-coverage", "1"]


def _cli(*args, timeout=600):
    return subprocess.run(
        [sys.executable, "-m", "orchestrator.cli", *args], capture_output=True, text=True, timeout=timeout
    )


def _read(path):
    """{topic: (schema name, [(log time ns, decoded message)])}; the file's summary."""
    topics = defaultdict(lambda: [None, []])
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        summary = reader.get_summary()
        for schema, channel, message, decoded in reader.iter_decoded_messages(log_time_order=False):
            topics[channel.topic][0] = schema.name
            topics[channel.topic][1].append((message.log_time, decoded))
    return dict(topics), summary


def _stamp_ns(header) -> int:
    return header.stamp.sec * 1_000_000_000 + header.stamp.nanosec


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    base = tmp_path_factory.mktemp("record")
    mcap = base / "run.mcap"
    proc = _cli("run", *RUN, "--out", str(base / "run"), "--record", str(mcap))
    assert proc.returncode == EXIT_NOT_COMPLETED, proc.stderr[-3000:]
    rep = json.loads((base / "run" / "report.json").read_text())
    return base, mcap, rep, _read(mcap)


def test_the_file_reads_back_as_written(recorded):
    _, _, rep, (topics, summary) = recorded
    assert summary is not None  # finished: the summary section is there
    written = rep["recording"]
    assert written["dropped_messages"] == 0 and written["error"] is None
    assert {t: (schema, len(msgs)) for t, (schema, msgs) in topics.items()} == {
        t: (v["type"], v["messages"]) for t, v in written["topics"].items()
    }
    per_robot = {
        "scan": "sensor_msgs/msg/LaserScan",
        "odom": "nav_msgs/msg/Odometry",
        "map": "nav_msgs/msg/OccupancyGrid",
        "pose": "geometry_msgs/msg/PoseStamped",
        "truth/pose": "geometry_msgs/msg/PoseStamped",
    }
    expected = {f"/{r}/{leaf}": t for r in ("r1", "r2") for leaf, t in per_robot.items()}
    expected |= {"/tf": "tf2_msgs/msg/TFMessage", "/clusters/r1/map": "nav_msgs/msg/OccupancyGrid"}
    expected |= {"/truth/map": "nav_msgs/msg/OccupancyGrid"}
    assert {t: schema for t, (schema, _) in topics.items()} == expected  # the robots merged into r1's frame
    for r in ("r1", "r2"):
        scans = rep["per_robot"][r]["scans_processed"]
        assert scans >= 590
        for leaf in ("scan", "odom", "pose", "truth/pose"):
            assert len(topics[f"/{r}/{leaf}"][1]) == scans, leaf  # every tick, every status
    assert len(topics["/tf"][1]) == 2 * rep["per_robot"]["r1"]["scans_processed"]
    for t, (_, msgs) in topics.items():
        for log_time, m in msgs:
            header = m.header if hasattr(m, "header") else m.transforms[0].header
            assert _stamp_ns(header) == log_time, t  # stamped with the sim clock
    last_scan = topics["/r1/scan"][1][-1][1]
    assert _stamp_ns(last_scan.header) == round(rep["sim_time_s"] * 1e9)
    assert last_scan.header.frame_id == "r1/base_link" and len(last_scan.ranges) > 100


def test_the_floor_plan_is_the_truth_the_run_is_scored_on(recorded):
    _, _, rep, (topics, _) = recorded
    ((log_time, plan),) = topics["/truth/map"][1]
    assert (log_time, plan.header.frame_id) == (0, "world")
    assert plan.info.resolution == pytest.approx(rep["params"]["score"]["truth_resolution_m"])
    cells = np.asarray(plan.data, np.int8)
    assert set(np.unique(cells).tolist()) == {-1, 0, 100}
    assert (cells == 0).sum() > (cells == 100).sum() > 0  # area1: more reachable floor than wall


def test_the_tf_tree_places_each_robot_in_the_world(recorded):
    _, _, _, (topics, _) = recorded
    edges = {(t.header.frame_id, t.child_frame_id) for _, m in topics["/tf"][1] for t in m.transforms}
    for r in ("r1", "r2"):
        assert {("world", f"{r}/map"), (f"{r}/map", f"{r}/odom"), (f"{r}/odom", f"{r}/base_link")} <= edges
        assert ("clusters/r1/map", f"clusters/r1/{r}/map") in edges
    assert ("world", "clusters/r1/map") in edges


@pytest.mark.parametrize(
    "topic,stem", [("/r1/map", "r1"), ("/r2/map", "r2"), ("/clusters/r1/map", "cluster-r1")]
)
def test_the_last_maps_are_the_run_folder_s(recorded, topic, stem):
    base, _, _, (topics, _) = recorded
    grid = topics[topic][1][-1][1]
    yaml = dict(
        line.split(": ", 1) for line in (base / "run" / "maps" / f"{stem}.yaml").read_text().splitlines()
    )
    assert grid.info.resolution == pytest.approx(float(yaml["resolution"]))
    x, y, _ = json.loads(yaml["origin"])
    assert (grid.info.origin.position.x, grid.info.origin.position.y) == (pytest.approx(x), pytest.approx(y))
    pgm = np.asarray(Image.open(base / "run" / "maps" / f"{stem}.pgm"))
    assert pgm.shape == (grid.info.height, grid.info.width)
    cells = np.asarray(grid.data, np.int8).reshape(grid.info.height, grid.info.width)
    assert ((cells >= -1) & (cells <= 100)).all()
    np.testing.assert_array_equal(trinary_image(cells), pgm)  # the same cells, the same row order


def test_recording_changes_nothing_of_the_run(recorded):
    base, _, _, _ = recorded
    proc = _cli("run", *RUN, "--out", str(base / "plain"))
    assert proc.returncode == EXIT_NOT_COMPLETED, proc.stderr[-3000:]
    for r in ("r1", "r2"):
        for name in (f"{r}.tum", f"{r}.online.tum", f"{r}.truth.tum"):
            a = (base / "run" / "trajectories" / name).read_bytes()
            assert a == (base / "plain" / "trajectories" / name).read_bytes(), name
        assert (base / "run" / "maps" / f"{r}.pgm").read_bytes() == (
            base / "plain" / "maps" / f"{r}.pgm"
        ).read_bytes()


def test_its_scans_replay_and_a_replay_records_the_log_s_stamps(recorded):
    base, mcap, _, (topics, _) = recorded
    again = base / "replay.mcap"
    proc = _cli(
        "replay", str(mcap), "--scan-topic", "/r2/scan", "--odom-topic", "/r2/odom", "--robots", "2",
        "--out", str(base / "replay"), "--record", str(again),
    )  # fmt: skip
    assert proc.returncode == EXIT_COMPLETED, proc.stderr[-3000:]
    rep = json.loads((base / "replay" / "report.json").read_text())
    recorded_scans = {log_time: m for log_time, m in topics["/r2/scan"][1]}
    played = sum(rep["per_robot"][r]["scans_processed"] for r in ("r1", "r2"))
    assert played >= len(recorded_scans) - 2  # two segments of the one log
    replayed, _ = _read(again)
    first_half = [t for t, _ in replayed["/r1/scan"][1]]
    second_half = [t for t, _ in replayed["/r2/scan"][1]]
    assert min(second_half) > max(first_half)  # r2 plays the log's second segment, at its stamps
    for log_time, m in replayed["/r1/scan"][1] + replayed["/r2/scan"][1]:
        original = recorded_scans[log_time]  # the log's stamps, not the replay's sim clock
        np.testing.assert_array_equal(np.asarray(m.ranges), np.asarray(original.ranges))


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_a_run_ended_by_a_signal_leaves_a_finished_file(tmp_path, procs, sig):
    mcap = tmp_path / "run.mcap"
    p = procs.start(
        "-m", "orchestrator.cli", "run", "--lockstep", "--lockstep-max-speed", "2", "--max-sim-time", "600",
        "--out", str(tmp_path / "run"), "--record", str(mcap),
        stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    deadline = time.monotonic() + 120
    for line in p.stderr:
        if line.startswith("ready:") or time.monotonic() > deadline:
            break
    time.sleep(4.0)  # some sim seconds at twice real time
    p.send_signal(sig)
    assert p.wait(timeout=120) == EXIT_INTERRUPTED
    topics, summary = _read(mcap)
    assert summary is not None
    rep = json.loads((tmp_path / "run" / "report.json").read_text())
    assert {t: len(m) for t, (_, m) in topics.items()} == {
        t: v["messages"] for t, v in rep["recording"]["topics"].items()
    }
    assert len(topics["/r1/scan"][1]) >= 20


def test_a_secure_fleet_lets_the_orchestrator_record_the_sensor_keys(tmp_path):
    mcap = tmp_path / "run.mcap"
    proc = _cli(
        "run",
        "--secure",
        "--lockstep",
        "--max-sim-time",
        "5",
        "--out",
        str(tmp_path / "run"),
        "--record",
        str(mcap),
    )
    assert proc.returncode == EXIT_NOT_COMPLETED, proc.stderr[-3000:]
    topics, _ = _read(mcap)
    for r in ("r1", "r2"):  # the access policy lets it subscribe to the world's scans and odometry
        assert (
            len(topics[f"/{r}/scan"][1])
            == len(topics[f"/{r}/odom"][1])
            == len(topics[f"/{r}/truth/pose"][1])
            >= 40
        )
