"""Bad input on the command line: one line on stderr, exit code 2, no traceback."""

import json
import os
import shutil
import subprocess
import sys

import pytest


def _cli(*args, cwd=None, env=None):
    return subprocess.run(
        [sys.executable, "-m", "orchestrator.cli", *args],
        capture_output=True,
        text=True,
        timeout=60,
        cwd=cwd,
        env=env,
    )


def _one_line_error(proc, *needles):
    assert proc.returncode == 2, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1, proc.stderr
    assert "Traceback" not in proc.stderr
    for n in needles:
        assert n in lines[0], lines[0]


@pytest.mark.parametrize(
    "args,needles",
    [
        (["run", "--robots", "two"], ["--robots", "two"]),
        (["run", "--robots", "0"], ["--robots", ">= 1", "got 0"]),
        (["run", "--until-coverage", "1.5"], ["--until-coverage"]),
        (["run", "--speed", "2", "--lockstep"], ["not allowed"]),
        (["run", "--speed", "2", "--lockstep-max-speed", "3"], ["lockstep_max_speed needs lockstep"]),
        (["run", "--frobnicate"], ["--frobnicate"]),
        (["bench", "nothing"], ["nothing"]),
        (["bench", "slam-accuracy", "--logs", "atlantis"], ["atlantis", "mit-csail"]),
        (["bench", "merge-pairs", "--strategies", "magic"], ["magic", "global"]),
        (["bench", "explore", "--robots", "1,two"], ["--robots", "1,two"]),
        (["bench", "explore", "--robots", "1,0"], ["--robots", "1 or more"]),
        (["bench", "explore", "--robots", "4,2"], ["robots: increasing fleet sizes"]),
        (["bench", "explore", "--world", "area7"], ["unknown world 'area7'", "office"]),
        (["bench", "explore", "--strategies", "greedy"], ["greedy", "minpos"]),
        (["run", "--cut", "r1:r2:9:3"], ["--cut", "FROM < UNTIL"]),
        (["fly"], ["fly"]),
        (["run", "--radio", "kernel"], ["radio kernel needs netns"]),
        (["run", "--netns", "--kernel-loss", "30"], ["link_loss_percent needs radio kernel"]),
        (["run", "--netns", "--radio", "kernel", "--kernel-loss", "101"], ["--kernel-loss", "<= 100"]),
        (["run", "--radio", "ether"], ["--radio", "ether"]),
        (["run", "--when-done", "sleep"], ["--when-done", "sleep", "return", "patrol", "stay"]),
        (["agent", "--id", "r1", "--run", "x", "--when-done", "sleep"], ["--when-done", "sleep"]),
    ],
)
def test_bad_flags(args, needles):
    _one_line_error(_cli(*args), *needles)


def test_bench_explore_names_a_malformed_world(tmp_path):
    bad = tmp_path / "bad.json"
    bad.write_text('{"name": "bad", "walls": [[0, 0, 1]], "starts": [[0.5, 0.5, 0]]}')
    _one_line_error(_cli("bench", "explore", "--world", str(bad), "--out", str(tmp_path / "out")), "walls[0]")
    assert not (tmp_path / "out").exists()  # nothing ran


def test_slam_accuracy_names_a_missing_log(tmp_path):
    _one_line_error(
        _cli("bench", "slam-accuracy", "--data", str(tmp_path), "--logs", "intel"), "intel-corrected.log.gz"
    )


def test_unknown_world():
    _one_line_error(_cli("run", "--world", "atlantis"), "atlantis", "area1")


def test_malformed_floor_plan(tmp_path):
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"name": "bad", "walls": [[0, 0, 1]], "starts": [[1, 1, 0]]}))
    _one_line_error(_cli("run", "--world", str(bad), "--out", str(tmp_path / "out")), "bad.json", "walls")
    assert not (tmp_path / "out").exists()
    garbage = tmp_path / "garbage.json"
    garbage.write_text("{not json")
    _one_line_error(_cli("run", "--world", str(garbage)), "garbage.json")


def test_help_lists_every_subcommand():
    proc = _cli("--help")
    assert proc.returncode == 0
    for word in ("run", "world", "agent", "bench"):
        assert word in proc.stdout
    for sub in ("run", "world", "agent", "bench"):
        assert _cli(sub, "--help").returncode == 0


@pytest.mark.parametrize(
    "bench, own, foreign",
    [
        (
            "merge-pairs",
            ["--data", "--strategies", "--seed", "--params", "--out"],
            ["--scans", "--runs", "--logs"],
        ),
        ("slam", ["--scans", "--world-sim-s", "--seed"], ["--data", "--runs", "--logs", "--max-sim-time"]),
        ("thesis", ["--runs", "--max-sim-time"], ["--scans", "--data", "--logs"]),
        ("alpha", ["--runs", "--max-sim-time"], ["--scans", "--data", "--logs", "--strategies"]),
        ("slam-accuracy", ["--data", "--logs", "--seed"], ["--scans", "--runs", "--strategies"]),
        ("chaos", ["--runs", "--scenarios", "--out"], ["--scans", "--data", "--logs", "--strategies"]),
        (
            "explore",
            ["--robots", "--world", "--runs", "--strategies", "--parallel", "--max-sim-time", "--out"],
            ["--scans", "--data", "--logs", "--scenarios", "--seed"],
        ),
    ],
)
def test_each_bench_has_its_own_flags(bench, own, foreign):
    proc = _cli("bench", bench, "--help")
    assert proc.returncode == 0, proc.stderr
    for flag in own:
        assert flag in proc.stdout, flag
    for flag in foreign:
        assert flag not in proc.stdout, flag


def test_the_defaults_shown_are_the_params_dataclasses():
    from protocol.run import RunParams
    from worldsim.params import WorldParams

    text = _cli("run", "--help").stdout
    assert f"(default {RunParams().robots})" in text and f"(default {WorldParams().link.base_loss:g})" in text
    assert "{single,basic,clustered,global}" in text
    replay = _cli("replay", "--help").stdout
    assert "number of robots, ids r1..rN (default 1)" in " ".join(replay.split())  # a replay's own default


def test_netns_without_its_tools_is_one_line(tmp_path):
    env = {**os.environ, "PATH": str(tmp_path / "no-tools-here")}
    proc = _cli("run", "--netns", "--robots", "1", "--out", str(tmp_path / "run"), env=env)
    _one_line_error(proc, "--netns needs ip, nft, ss")


@pytest.fixture(scope="module")
def fleet_dir(tmp_path_factory):
    d = tmp_path_factory.mktemp("keys") / "fleet"
    done = _cli("keys", "init", "--fleet", str(d), "--robots", "r1", "r2")
    assert done.returncode == 0, done.stderr
    assert "r1, r2, world, orchestrator, router" in done.stdout
    return d


@pytest.mark.parametrize(
    "spoil,file,needle",
    [
        (lambda d: (d / "fleet.toml").write_text("[members]\nr1 = 3\n"), "fleet.toml", "role 3"),
        (lambda d: (d / "fleet.toml").write_text("members = ["), "fleet.toml", "not a TOML roster"),
        (lambda d: (d / "r1.pem").write_bytes(b"\x00garbage"), "r1.pem", "not a PEM certificate"),
        (lambda d: (d / "world.key").write_text("garbage"), "world.key", "not an unencrypted PEM"),
        (lambda d: (d / "orchestrator.key").write_text("garbage"), "orchestrator.key", "not an unencrypted"),
        (lambda d: shutil.copy(d / "r2.pem", d / "r1.pem"), "r1.pem", "common name"),
        (lambda d: (d / "ca.pem").unlink(), "ca.pem", "no such certificate"),
        (lambda d: shutil.copy(d / "r1.key", d / "r2.key"), "r2.key", "not the private key of"),
    ],
)
def test_a_malformed_fleet_is_one_line_naming_the_file(fleet_dir, tmp_path, spoil, file, needle):
    d = tmp_path / "fleet"
    shutil.copytree(fleet_dir, d)
    spoil(d)
    member = {"r1.pem": "agent", "world.key": "world"}.get(file)
    if member == "agent":
        proc = _cli("agent", "--id", "r1", "--run", "x", "--fleet", str(d))
    elif member == "world":
        proc = _cli("world", "--run", "x", "--fleet", str(d))
    else:
        proc = _cli("run", "--fleet", str(d), "--out", str(tmp_path / "run"))
    _one_line_error(proc, str(d / file), needle)


def test_a_missing_fleet_or_one_without_the_run_s_robots_is_one_line(fleet_dir, tmp_path):
    _one_line_error(_cli("run", "--fleet", str(tmp_path / "none")), "no such fleet directory")
    proc = _cli("run", "--fleet", str(fleet_dir), "--robots", "3", "--out", str(tmp_path / "run"))
    _one_line_error(proc, str(fleet_dir), "robots r3 are not robot members")
    _one_line_error(
        _cli("keys", "init", "--fleet", str(fleet_dir), "--robots", "r1"), "not an empty directory"
    )
    _one_line_error(_cli("run", "--secure", "--netns", "--radio", "kernel"), "links only through its router")
    _one_line_error(
        _cli("agent", "--id", "r9", "--run", "x", "--fleet", str(fleet_dir)), "'r9' is not a member"
    )


OFF_LOOPBACK = "192.0.2.1"  # TEST-NET-1 (RFC 5737): refused before any session opens, never reached


@pytest.mark.parametrize(
    "command",
    [
        ["agent", "--id", "r1", "--run", "x", "--connect"],
        ["world", "--run", "x", "--listen"],
        ["router", "--listen"],
    ],
)
def test_a_plain_off_loopback_endpoint_is_refused_before_the_session_opens(command):
    proc = _cli(*command, f"tcp/{OFF_LOOPBACK}:7447")
    _one_line_error(proc, f"'tcp/{OFF_LOOPBACK}:7447' refused", "not loopback", "--insecure")


@pytest.mark.parametrize(
    "text,needle",
    [
        ("{ listen: ", "not a zenoh config"),
        ("{ scouting: { multicast: { enabled: true } } }", "--multicast-interface NAME"),
        (f'{{ connect: {{ endpoints: ["udp/{OFF_LOOPBACK}:7447"] }} }}', "not loopback"),
    ],
)
def test_a_bad_zenoh_config_file_is_one_line_naming_it(tmp_path, text, needle):
    path = tmp_path / "site.json5"
    path.write_text(text)
    for command in (["agent", "--id", "r1", "--run", "x"], ["world", "--run", "x"], ["router"]):
        _one_line_error(_cli(*command, "--zenoh-config", str(path)), f"{path}: ", needle)


@pytest.mark.parametrize(
    "record,needle",
    [
        ("no-such-dir/run.mcap", "No such file or directory"),
        ("a-file/run.mcap", "Not a directory"),
        ("folder.mcap", "a directory is there"),
        ("run.bag", "must end in .mcap"),
        ("taken.mcap", "--overwrite"),
    ],
)
def test_an_unwritable_record_path_is_one_line_before_anything_starts(tmp_path, record, needle):
    (tmp_path / "a-file").write_text("")
    (tmp_path / "folder.mcap").mkdir()
    (tmp_path / "taken.mcap").write_bytes(b"kept")
    out = tmp_path / "out"
    proc = _cli("run", "--record", str(tmp_path / record), "--out", str(out))
    _one_line_error(proc, f"--record {tmp_path / record}", needle)
    assert not out.exists()  # no run folder: nothing started
    assert (tmp_path / "taken.mcap").read_bytes() == b"kept"


def test_a_view_port_in_use_is_one_line_before_anything_starts(tmp_path):
    import socket

    with socket.socket() as holder:
        holder.bind(("127.0.0.1", 0))
        holder.listen()
        port = holder.getsockname()[1]
        proc = _cli("run", "--view", "--view-port", str(port), "--out", str(tmp_path / "run"))
    _one_line_error(proc, f"--view-port {port}", "in use")
    assert not (tmp_path / "run").exists()


@pytest.mark.parametrize(
    "args,needles",
    [
        (["run", "--view", "--view-port", "70000"], ["--view-port", "<= 65535"]),
        (["run", "--view-port", "0"], ["--view-port: only with --view"]),
        (["replay", "x.clf", "--view"], ["x.clf: no such log"]),  # replay takes --view too
        (["view", "--run", "nosuch"], ["nosuch: no running run there"]),
        (["view"], ["--run"]),
    ],
)
def test_bad_view_flags(args, needles):
    _one_line_error(_cli(*args), *needles)


def test_view_of_a_run_id_where_no_fleet_answers_is_one_line(tmp_path):
    """Nothing listens at the endpoint: no fleet is heard within view.attach_timeout_s."""
    import socket

    with socket.socket() as s:  # a loopback port that was free a moment ago
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    params = tmp_path / "p.toml"
    params.write_text("[view]\nattach_timeout_s = 1.0\n")
    proc = _cli("view", "--run", "nosuch", "--connect", f"tcp/127.0.0.1:{port}", "--params", str(params))
    _one_line_error(proc, "no fleet of run nosuch answered", f"tcp/127.0.0.1:{port}", "within 1 s")


def test_view_of_a_folder_whose_control_file_is_malformed_is_one_line(tmp_path):
    (tmp_path / "control.json").write_text("{not json")
    _one_line_error(_cli("view", "--run", str(tmp_path)), "control.json: unreadable")
