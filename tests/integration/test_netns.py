"""A fleet in its own network namespace (``clusterslam run --netns``): real processes on their
own loopback addresses, real zenoh links between them, real nftables faults. Skipped with a
one-line reason where namespaces or nft are not available."""

import json
import math
import shutil
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path

import pytest

from orchestrator.fleet_keys import KeysParams, init_fleet
from orchestrator.netns import robot_addresses

pytestmark = pytest.mark.integration

RUN_TIMEOUT_S = 120  # wall s one short run may take at most
IDS = ["r1", "r2", "r3"]
PORT = 7447  # the plan's (KernelParams.port)


def _namespaces_unavailable() -> str | None:
    if shutil.which("nft") is None:
        return "nft is not installed (apt-get install nftables)"
    try:
        done = subprocess.run(["unshare", "-n", "true"], capture_output=True, timeout=10)
    except (OSError, subprocess.TimeoutExpired) as e:
        return f"unshare -n is not available: {e}"
    return f"unshare -n is not allowed here: {done.stderr.decode().strip()}" if done.returncode else None


SKIP_REASON = _namespaces_unavailable()
needs_netns = pytest.mark.skipif(SKIP_REASON is not None, reason=SKIP_REASON or "")


def _run_args(out: Path, *extra: str) -> list[str]:
    return [
        sys.executable,
        "-m",
        "orchestrator.cli",
        "run",
        "--netns",
        "--radio",
        "kernel",
        "--world",
        "area1",
        "--robots",
        str(len(IDS)),
        "--max-sim-time",
        "35",
        "--until-coverage",
        "1",
        "--out",
        str(out),
        *extra,
    ]


def _processes_naming(path: Path) -> list[int]:
    """Live processes whose command line names ``path`` (every child of a run names its folder)."""
    found = []
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                if str(path).encode() in (entry / "cmdline").read_bytes():
                    found.append(int(entry.name))
            except OSError:
                continue
    return found


def _finished(proc: subprocess.Popen, out: Path) -> tuple[dict, str]:
    """(the run's report, its stdout: the summary) once it has ended."""
    try:
        stdout, _ = proc.communicate(timeout=RUN_TIMEOUT_S)
    finally:
        if proc.poll() is None:
            proc.kill()  # the process this test started
            proc.wait(timeout=10)
    assert proc.returncode in (0, 3), (out / "logs" / "world.log").read_text(errors="replace")[-2000:]
    assert _processes_naming(out) == []  # nothing of the run is left
    return json.loads((out / "report.json").read_text()), stdout or ""


@needs_netns
def test_robot_links_are_bound_lose_30_percent_in_the_kernel_and_ctl_reaches_the_run(tmp_path):
    out = tmp_path / "loss"
    proc = subprocess.Popen(
        _run_args(out, "--kernel-loss", "30", "--kernel-loss-from", "fixed"),
        stdin=subprocess.DEVNULL,
        stdout=subprocess.DEVNULL,
    )
    deadline = time.monotonic() + RUN_TIMEOUT_S
    while not (out / "control.json").exists() and proc.poll() is None and time.monotonic() < deadline:
        time.sleep(0.1)
    ctl = subprocess.run(
        [sys.executable, "-m", "orchestrator.cli", "ctl", str(out), "kill", "r9"],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert ctl.returncode == 2 and "'r9' is not a robot of this run" in ctl.stderr, ctl.stdout + ctl.stderr
    kernel = _finished(proc, out)[0]["kernel"]

    addresses = robot_addresses(IDS)
    links = [(p, local.rpartition(":")[0], peer) for p, local, peer in kernel["links"]]
    for i, a in enumerate(IDS):  # each robot reaches the hub, the world and the later robots from its address
        own = addresses[a]
        assert ("tcp", own, f"127.0.0.1:{PORT}") in links
        assert ("tcp", own, f"127.0.0.2:{PORT}") in links
        for b in IDS[i + 1 :]:
            assert ("udp", own, f"{addresses[b]}:{PORT}") in links
    robot_ports = {f"{addr}:{PORT}" for addr in addresses.values()}
    assert not [link for link in links if link[2] in robot_ports and link[1] not in addresses.values()]

    seen, dropped = kernel["seen_packets"], kernel["dropped_packets"]
    assert seen >= 300, kernel["pairs"]
    bound = 4.0 * math.sqrt(0.3 * 0.7 / seen)  # 4 sigma of a binomial fraction
    assert abs(dropped / seen - 0.30) <= bound, (dropped, seen)
    assert all(c["dropped_packets"] > 0 for c in kernel["pairs"].values()), kernel["pairs"]


@needs_netns
def test_a_kernel_partition_stops_the_pair_while_world_traffic_flows(tmp_path):
    out = tmp_path / "cut"
    scenario = tmp_path / "cut.json"
    cut = {"at_s": 8.0, "do": "cut", "robot": "r1", "peer": "r2", "for_s": 15.0}
    scenario.write_text(json.dumps({"action": [cut]}))
    proc = subprocess.Popen(
        _run_args(out, "--chaos", str(scenario), "--kernel-loss-from", "fixed"),
        stdin=subprocess.DEVNULL,
        stdout=subprocess.DEVNULL,
    )
    kernel = _finished(proc, out)[0]["kernel"]
    cut_at, heal_at = kernel["faults"]
    assert (cut_at["do"], cut_at["loss_percent"], heal_at["do"], heal_at["loss_percent"]) == (
        "cut",
        100,
        "heal",
        0,
    )
    for direction in ("r1>r2", "r2>r1"):
        seen = heal_at["counters"][direction]["seen_packets"] - cut_at["counters"][direction]["seen_packets"]
        dropped = (
            heal_at["counters"][direction]["dropped_packets"]
            - cut_at["counters"][direction]["dropped_packets"]
        )
        assert seen > 0 and dropped == seen, (direction, seen, dropped)  # tried, and nothing passed
        final = kernel["pairs"][direction]
        passed_before_heal = heal_at["counters"][direction]["seen_packets"] - dropped
        assert (
            final["seen_packets"] - final["dropped_packets"] > passed_before_heal
        )  # healed: it passes again
    assert kernel["pairs"]["r1>r3"]["dropped_packets"] == 0 and kernel["pairs"]["r1>r3"]["seen_packets"] > 0
    ticks = (heal_at["t_s"] - cut_at["t_s"]) / 0.1
    for rid in IDS:  # the world's scans reached every robot all through the cut
        assert heal_at["scans_processed"][rid] - cut_at["scans_processed"][rid] >= 0.9 * ticks


@needs_netns
def test_the_world_link_table_drives_the_kernel(tmp_path):
    out = tmp_path / "world"
    proc = subprocess.Popen(  # a radio range shorter than any two robots are apart: nobody hears anybody
        _run_args(out, "--radio-range", "0.4", "--max-sim-time", "15"),
        stdin=subprocess.DEVNULL,
        stdout=subprocess.DEVNULL,
    )
    rep, _ = _finished(proc, out)
    kernel = rep["kernel"]
    assert kernel["loss_from"] == "world" and kernel["world_updates"] >= 1
    assert set(kernel["final_loss_percent"].values()) == {100}, kernel["final_loss_percent"]
    assert kernel["dropped_packets"] >= 0.9 * kernel["seen_packets"] > 0, kernel["pairs"]
    assert rep["merges"]["data_exchanges"] == 0


@needs_netns
def test_tcp_robot_links_are_bound_too(tmp_path):
    out = tmp_path / "tcp"
    proc = subprocess.Popen(
        _run_args(out, "--robot-link", "tcp", "--kernel-loss-from", "fixed", "--max-sim-time", "10"),
        stdin=subprocess.DEVNULL,
        stdout=subprocess.PIPE,
        text=True,
    )
    rep, summary = _finished(proc, out)
    kernel = rep["kernel"]
    addresses = robot_addresses(IDS)
    links = {(p, local.rpartition(":")[0], peer) for p, local, peer in kernel["links"]}
    for i, a in enumerate(IDS):
        for b in IDS[i + 1 :]:  # the connecting side's socket, from its own address
            assert ("tcp", addresses[a], f"{addresses[b]}:{PORT}") in links
    assert kernel["dropped_packets"] == 0 < kernel["seen_packets"]
    assert f"kernel: dropped 0 of {kernel['seen_packets']} robot-pair packets" in summary


@needs_netns
def test_a_robot_spawned_into_a_netns_run_links_from_its_own_address_and_merges(tmp_path):
    out = tmp_path / "spawn"
    scenario = tmp_path / "spawn.json"  # r3 joins at r1's start (area1's first), after r1 has left it
    scenario.write_text(
        json.dumps({"action": [{"at_s": 6.0, "do": "spawn", "robot": "r3", "pose": [12.0, 9.0, 0.0]}]})
    )
    args = _run_args(out, "--chaos", str(scenario), "--kernel-loss-from", "fixed", "--max-sim-time", "45")
    args[args.index("--robots") + 1] = "2"
    proc = subprocess.Popen(args, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL)
    rep, _ = _finished(proc, out)
    kernel = rep["kernel"]
    for direction in ("r1>r3", "r3>r1", "r2>r3", "r3>r2"):  # its own pair links, counted by the kernel
        assert kernel["pairs"][direction]["seen_packets"] > 0, kernel["pairs"]
    assert [e["who"] for e in rep["events"] if e["kind"] == "spawned"] == ["r3"]
    final = {member for c in rep["clusters"]["final"] for member in c["members"] if "r3" in c["members"]}
    assert final >= {"r3"} and final & {"r1", "r2"}, rep["clusters"]["final"]


@needs_netns
def test_a_world_restarted_in_a_netns_run_listens_where_it_did_and_the_robots_go_on(tmp_path):
    out = tmp_path / "world-restart"
    scenario = tmp_path / "restart.json"
    scenario.write_text(json.dumps({"action": [{"at_s": 8.0, "do": "restart", "robot": "world"}]}))
    args = _run_args(out, "--chaos", str(scenario), "--kernel-loss-from", "fixed", "--max-sim-time", "25")
    proc = subprocess.Popen([*args, "--lockstep"], stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL)
    rep, _ = _finished(proc, out)
    (restarted,) = [e for e in rep["events"] if e["kind"] == "world-restarted"]
    assert rep["sim_time_s"] == pytest.approx(25.0)  # the new world's ticks went on to the end
    assert "restart 1: resuming after tick" in (out / "logs" / "world.2.log").read_text()
    for rid in IDS:  # each robot took the new world and its scans after it
        assert "a new world (epoch" in (out / "logs" / f"{rid}.log").read_text()
        assert rep["per_robot"][rid]["scans_processed"] >= 0.9 * 25.0 / 0.1, rep["per_robot"][rid]
    assert rep["exit_codes"]["world"] == 0 and restarted["t_s"] >= 8.0


ROUTER = f"127.0.0.3:{PORT}"  # a secure run's router (orchestrator.netns.ROUTER_ADDRESS)
OWN = {"orchestrator": "127.0.0.1", "world": "127.0.0.2", **robot_addresses(IDS[:2])}


def _probe(pid: int, fleet: Path, other: Path, run_id: str) -> dict:
    """What netns_probe finds inside the namespace of the run's orchestrator ``pid``."""
    done = subprocess.run(
        ["nsenter", "-t", str(pid), "-n", "--", sys.executable, "-m", "tests.integration.netns_probe",
         "--fleet", str(fleet), "--other-fleet", str(other), "--run", run_id, "--endpoint", f"tls/{ROUTER}"],
        capture_output=True, text=True, timeout=60, cwd=Path(__file__).parents[2],
    )  # fmt: skip
    assert done.returncode == 0, done.stderr[-2000:]
    return json.loads(done.stdout)


@needs_netns
def test_a_secure_fleet_in_a_namespace_links_only_by_mtls_through_its_router(tmp_path):
    """The world, the router, the hub and each agent on its own 127.0.0.x, linked only by mTLS
    to the router: the run makes its merge; a process without a fleet certificate, or with
    another fleet's, is refused by every listener there and gets nothing; one of the fleet's
    own members (r3, not in the run) hears the run, so the probe can tell, and its stops are
    dropped by the router (only the orchestrator may stop)."""
    fleet, other, out = tmp_path / "fleet", tmp_path / "other", tmp_path / "secure"
    init_fleet(fleet, ["r1", "r2", "r3"])
    init_fleet(other, ["r1", "r2"])
    proc = subprocess.Popen(
        [sys.executable, "-m", "orchestrator.cli", "run", "--secure", "--netns", "--fleet", str(fleet),
         "--robots", "2", "--max-sim-time", "60", "--until-coverage", "1", "--lockstep-max-speed", "2",
         "--out", str(out)],
        stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
    )  # fmt: skip
    deadline = time.monotonic() + RUN_TIMEOUT_S
    status = out / "logs" / "world.log"
    while proc.poll() is None and time.monotonic() < deadline and "starting" not in _text(status):
        time.sleep(0.2)
    control = json.loads((out / "control.json").read_text())
    found = _probe(control["netns_pid"], fleet, other, control["run"])
    ctl = subprocess.run(  # ctl links to the router as a client, with the orchestrator's certificate
        [sys.executable, "-m", "orchestrator.cli", "ctl", str(out), "kill", "r9"],
        capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert ctl.returncode == 2 and "'r9' is not a robot of this run" in ctl.stderr, ctl.stdout + ctl.stderr
    rep, _ = _finished(proc, out)

    assert found["listeners"] == [ROUTER]  # nothing else listens: every link is to the router
    to_router = {local.rpartition(":")[0] for local, peer in found["links"] if peer == ROUTER}
    assert to_router >= set(OWN.values()), found["links"]  # each process from its own address
    assert all(ROUTER in (local, peer) for local, peer in found["links"]), found["links"]
    for who in ("stranger_client", "other_fleet"):
        assert found[who]["refused"] and found[who]["heard"] == 0, found
    assert found["stranger_peer"]["heard"] == 0 and found["stranger_peer"]["linked_to"] == 0, found
    assert found["insider"]["refused"] is None and found["insider"]["heard"] >= 1, found

    assert rep["stop_reason"] == "sim time limit 60 s", rep["stop_reason"]  # r3's stops never arrived
    merges = rep["merges"]
    assert merges["successful_transformations"] >= 1 and merges["false_merges"] == 0, merges
    assert rep["clusters"]["final"][0]["members"] == ["r1", "r2"]
    assert all(rep["per_robot"][r]["bad_messages"] == 0 for r in ("r1", "r2"))
    assert rep["exit_codes"]["router"] == 0 and "kernel" not in rep
    assert f"listening on tls/{ROUTER}" in (out / "logs" / "router.log").read_text()


@needs_netns
def test_a_fleet_whose_router_certificate_does_not_name_its_netns_address_is_one_line(tmp_path):
    fleet = tmp_path / "fleet"
    init_fleet(fleet, ["r1", "r2"], replace(KeysParams(), router_hosts=()))
    done = subprocess.run(
        [sys.executable, "-m", "orchestrator.cli", "run", "--secure", "--netns", "--fleet", str(fleet),
         "--out", str(tmp_path / "run")],
        capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    lines = done.stderr.strip().splitlines()
    assert done.returncode == 2 and len(lines) == 1, done.stderr
    assert f"{fleet / 'router.pem'}: does not name 127.0.0.3" in lines[0]


def _text(path: Path) -> str:
    try:
        return path.read_text(errors="replace")
    except FileNotFoundError:
        return ""


def test_a_plain_off_loopback_endpoint_is_refused_before_any_session_opens(tmp_path):
    """A validation only: 192.0.2.1 (TEST-NET-1) is refused before zenoh.open, never reached."""
    fleet = tmp_path / "fleet"
    init_fleet(fleet, ["r1"])
    for extra, needle in (
        ([], "off-loopback links must be tls/ or quic/ with mTLS"),
        (["--fleet", str(fleet)], "off-loopback links must be tls/ or quic/ with mTLS"),
        (["--fleet", str(fleet), "--insecure"], "a fleet session links over tls/ or quic/ only"),
    ):
        done = subprocess.run(
            [sys.executable, "-m", "orchestrator.cli", "agent", "--id", "r1", "--run", "x", "--client",
             "--connect", "tcp/192.0.2.1:7447", *extra],
            capture_output=True, text=True, timeout=60,
        )  # fmt: skip
        lines = done.stderr.strip().splitlines()
        assert done.returncode == 2 and len(lines) == 1 and needle in lines[0], done.stderr
