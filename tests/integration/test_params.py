"""Params end to end, with real processes: a run records its effective params (report.json
and params.toml), `--params` on that file repeats it exactly, flags overlay the file, and a
bad file is one line and exit 2 before anything starts."""

import json
import subprocess
import sys
import tomllib

import pytest

from orchestrator.run import EXIT_NOT_COMPLETED

pytestmark = pytest.mark.integration


def _cli(*args, timeout=300):
    return subprocess.run(
        [sys.executable, "-m", "orchestrator.cli", *args], capture_output=True, text=True, timeout=timeout
    )


@pytest.fixture(scope="module")
def first_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("params") / "first"
    proc = _cli(
        "run",
        "--seed",
        "4",
        "--max-sim-time",
        "20",
        "--until-coverage",
        "1",
        "--mode",
        "basic",
        "--radio-loss",
        "0.1",
        "--out",
        str(out),
    )
    assert proc.returncode == EXIT_NOT_COMPLETED, proc.stderr
    return out


def test_the_run_folder_records_the_effective_params(first_run):
    params = json.loads((first_run / "report.json").read_text())["params"]
    file = tomllib.loads((first_run / "params.toml").read_text())
    for table in (params, file):
        assert table["run"]["seed"] == 4 and table["run"]["max_sim_time_s"] == 20.0
        assert table["agent"]["meeting"]["mode"] == "basic" and table["world"]["link"]["base_loss"] == 0.1
        assert table["agent"]["robot"]["slam"]["submaps"]["resolution_m"] == 0.05  # defaults too
    assert set(file) == {"run", "world", "agent", "score", "report", "record", "view"}


def test_params_from_a_run_folder_repeat_the_run(first_run, tmp_path):
    again = tmp_path / "again"
    proc = _cli("run", "--params", str(first_run / "params.toml"), "--out", str(again))
    assert proc.returncode == EXIT_NOT_COMPLETED, proc.stderr
    for name in ("r1.tum", "r2.tum", "r1.online.tum", "r2.online.tum"):
        assert (again / "trajectories" / name).read_bytes() == (
            first_run / "trajectories" / name
        ).read_bytes()
    assert (again / "maps" / "r1.pgm").read_bytes() == (first_run / "maps" / "r1.pgm").read_bytes()
    assert (again / "params.toml").read_text() == (first_run / "params.toml").read_text()


def test_a_flag_overlays_the_file(first_run, tmp_path):
    out = tmp_path / "one"
    proc = _cli(
        "run",
        "--params",
        str(first_run / "params.toml"),
        "--robots",
        "1",
        "--max-sim-time",
        "5",
        "--out",
        str(out),
    )
    assert proc.returncode == EXIT_NOT_COMPLETED, proc.stderr
    run = json.loads((out / "report.json").read_text())["params"]["run"]
    assert run["robots"] == 1 and run["max_sim_time_s"] == 5.0 and run["seed"] == 4  # the rest from the file


RUN = ["run"]
AGENT = ["agent", "--id", "r1", "--run", "x"]
WORLD = ["world", "--run", "x"]
BENCH = ["bench", "thesis"]


@pytest.mark.parametrize(
    "text, needle, commands",
    [
        (
            "[agent.meeting]\nalpah = 3\n",
            "agent.meeting.alpah: no such field in MeetingParams",
            (RUN, AGENT, BENCH),
        ),
        ('[run]\nrobots = "two"\n', "run.robots: expected an integer, got 'two'", (RUN, AGENT, WORLD, BENCH)),
        ("[run]\nrobots = 0\n", "RunParams.robots must be >= 1, got 0", (RUN, AGENT, WORLD, BENCH)),
        ("[wrld]\n", "wrld: no such section", (RUN, AGENT, WORLD, BENCH)),
        ("[run\n", "bad.toml: ", (RUN, AGENT, WORLD, BENCH)),
    ],
)
def test_a_bad_params_file_is_one_line_and_exit_2(tmp_path, text, needle, commands):
    bad = tmp_path / "bad.toml"
    bad.write_text(text)
    out = tmp_path / "out"
    for command in commands:
        proc = _cli(*command, "--params", str(bad), *(["--out", str(out)] if command in (RUN, BENCH) else []))
        lines = proc.stderr.strip().splitlines()
        assert proc.returncode == 2 and len(lines) == 1 and "Traceback" not in proc.stderr, proc.stderr
        assert needle in lines[0], lines[0]
    assert not out.exists()


def test_a_replay_repeats_from_its_folder_and_never_drives(first_run, tmp_path):
    from tests.harness.simlog import record_log

    log = tmp_path / "sim.log"
    record_log(log, 120)
    replay = tmp_path / "replay"
    proc = _cli("replay", str(log), "--poses-are-reference", "--robots", "2", "--out", str(replay))
    assert proc.returncode == 0, proc.stderr
    again = tmp_path / "again"
    proc = _cli("replay", "--params", str(replay / "params.toml"), "--out", str(again))  # no LOG: the file's
    assert proc.returncode == 0, proc.stderr
    for name in ("r1.tum", "r2.tum"):
        assert (again / "trajectories" / name).read_bytes() == (replay / "trajectories" / name).read_bytes()
    # a run's params (driving robots) given to a replay: the log still drives
    driven = tmp_path / "driven"
    proc = _cli(
        "replay",
        str(log),
        "--params",
        str(first_run / "params.toml"),
        "--poses-are-reference",
        "--out",
        str(driven),
    )
    assert proc.returncode == 0, proc.stderr
    rep = json.loads((driven / "report.json").read_text())
    assert rep["params"]["agent"]["robot"]["drive"] is False
    assert {p["final_state"] for p in rep["per_robot"].values()} == {"driven"}
    assert rep["stop_reason"] == "end of the log"
