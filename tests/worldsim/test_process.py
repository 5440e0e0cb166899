"""The world process over real zenoh on loopback, with the test acting as the agents."""

import argparse
import json
import os
import signal
import subprocess
import sys
import time
import uuid
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
import zenoh

from protocol import codec
from protocol.keys import Keys
from protocol.messages import Hold, LaserScan, Release, Stop, TruthFrame, VelocityCommand
from protocol.net import locators, open_session
from worldsim import process

ROOT = Path(__file__).resolve().parents[2]
ROBOTS = ("r1", "r2")


def _args(**kw):
    p = argparse.ArgumentParser()
    process.add_arguments(p)
    argv = []
    for k, v in kw.items():
        flag = "--" + k.replace("_", "-")
        argv += [flag] if v is True else [flag, str(v)]
    return p.parse_args(argv)


def test_a_bad_world_is_one_line_on_stderr_and_exit_2(capsys):
    assert process.run(_args(world="area7", run="t1")) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "unknown world 'area7'" in err
    assert process.run(_args(world="area1", run="bad run id")) == 2
    assert process.run(_args(world="area1", run="t1", listen="tcp/" + ".".join(["0"] * 4) + ":0")) == 2


def test_holds_need_lockstep(capsys):
    assert process.run(_args(world="area1", run="t1", speed=1, hold_at_snapshots=True)) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "--hold-at-snapshots needs --lockstep" in err


@pytest.mark.parametrize(
    "before_s, stamp_s, starts",
    [(1.9, 2.0, True), (2.0, 2.1, False), (0.0, 0.1, False), (3.9, 4.0000001, True), (1.0, 5.0, True)],
)
def test_an_interval_starts_where_an_agent_takes_its_snapshot(before_s, stamp_s, starts):
    assert process.starts_interval(before_s, stamp_s, 2.0) is starts


def test_without_agents_the_ready_timeout_names_the_missing(capsys):
    code = process.run(
        _args(world="area1", robots=2, run=f"t{uuid.uuid4().hex[:8]}", ready_timeout=0.5, await_observer=True)
    )
    assert code == 1
    assert "no liveliness token from: r1, r2, observer" in capsys.readouterr().err


def _resume_file(tmp_path, table=None):
    path = tmp_path / "resume.json"
    robots = [
        {"robot": "r1", "pose": [12.0, 9.0, 0.0]},
        {"robot": "r3", "pose": [5.0, 9.0, 0.0], "agent": False},
    ]
    path.write_text(json.dumps(table or {"restarts": 1, "seq": 50, "stamp_s": 5.0, "robot": robots}))
    return path


def test_a_bad_resume_file_is_one_line_on_stderr_and_exit_2(tmp_path, capsys):
    bad = _resume_file(tmp_path, {"seq": "late"})
    assert process.run(_args(world="area1", run="t1", resume=bad)) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and f"{bad}: seq: expected an integer, got 'late'" in err, err
    good = _resume_file(tmp_path)
    assert process.run(_args(log="some.log", run="t1", resume=good)) == 2
    assert "--resume: a log replay plays its log from the start" in capsys.readouterr().err


def test_a_resumed_world_waits_for_the_agents_its_resume_names(tmp_path, capsys):
    resume = _resume_file(tmp_path)
    run = f"t{uuid.uuid4().hex[:8]}"
    code = process.run(
        _args(world="area1", robots=2, run=run, ready_timeout=0.5, await_observer=True, resume=resume)
    )
    assert code == 1
    err = capsys.readouterr().err
    assert "restart 1: resuming after tick 50 (sim time 5 s)" in err
    assert "no liveliness token from: r1, observer" in err  # not r2 (not in the world), nor r3


def _start_world(endpoint, run, *extra):
    return subprocess.Popen(
        [
            sys.executable,
            "-m",
            "worldsim.process",
            "--world",
            "area1",
            "--robots",
            "2",
            "--seed",
            "4",
            "--run",
            run,
            "--connect",
            endpoint,
            "--ready-timeout",
            "30",
            *extra,
        ],
        cwd=ROOT,
        env=dict(os.environ, PYTHONPATH=str(ROOT), PYTHONUNBUFFERED="1"),
        stdin=subprocess.DEVNULL,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
    )


def _drain(sub, cls):
    out = []
    while (s := sub.try_recv()) is not None:
        out.append(codec.decode(s.payload.to_bytes(), cls))
    return out


@dataclass
class _FakeAgents:
    """A world process with this test's session standing in for agents r1 and r2:
    their scan subscribers, the truth subscriber and their command publishers."""

    session: zenoh.Session
    keys: Keys
    proc: subprocess.Popen
    scans: dict
    truth_sub: object
    cmd_pubs: dict

    def sigterm(self) -> str:
        """Stop the world with SIGTERM; its stderr (it must exit 0)."""
        self.proc.send_signal(signal.SIGTERM)
        _, err = self.proc.communicate(timeout=15)
        assert self.proc.returncode == 0, err
        return err


@contextmanager
def _world_with_fake_agents(*world_args):
    keys = Keys(f"t{uuid.uuid4().hex[:10]}")
    session = open_session(listen=["tcp/127.0.0.1:0"])
    proc = None
    try:
        scans = {
            r: session.declare_subscriber(keys.scan(r), zenoh.handlers.FifoChannel(1024)) for r in ROBOTS
        }
        truth_sub = session.declare_subscriber(keys.truth, zenoh.handlers.FifoChannel(1024))
        cmd_pubs = {
            r: session.declare_publisher(keys.cmd(r), congestion_control=zenoh.CongestionControl.BLOCK)
            for r in ROBOTS
        }
        proc = _start_world(locators(session)[0], keys.run, *world_args)
        tokens = [session.liveliness().declare_token(keys.alive(r)) for r in ROBOTS]
        yield _FakeAgents(session, keys, proc, scans, truth_sub, cmd_pubs)
        for t in tokens:
            t.undeclare()
    finally:
        if proc is not None and proc.poll() is None:
            os.kill(proc.pid, signal.SIGKILL)
            proc.wait(timeout=10)
        session.close()


@pytest.mark.integration
def test_lockstep_world_waits_for_every_agent_and_stops_on_sigterm():
    robots = ROBOTS
    with _world_with_fake_agents("--lockstep") as w:
        proc, scans, truth_sub, cmd_pubs = w.proc, w.scans, w.truth_sub, w.cmd_pubs
        answered, latest, violations, epochs = 0, {r: 0 for r in robots}, [], set()
        deadline = time.monotonic() + 60.0
        while answered < 20 and time.monotonic() < deadline and proc.poll() is None:
            for r in robots:
                for scan in _drain(scans[r], LaserScan):
                    if scan.seq > answered + 1:
                        violations.append((r, scan.seq, answered))
                    latest[r] = max(latest[r], scan.seq)
                    epochs.add(scan.epoch)
            if all(latest[r] >= answered + 1 for r in robots):
                answered += 1
                if answered == 3:  # an answer from an agent of an earlier world: not one
                    stale = VelocityCommand(
                        robot="r1", seq=answered, v=0.4, w=0.3, epoch=next(iter(epochs)) ^ 1
                    )
                    cmd_pubs["r1"].put(codec.encode(stale))
                    time.sleep(0.3)
                for r in robots:
                    cmd = VelocityCommand(robot=r, seq=answered, v=0.4, w=0.3, epoch=next(iter(epochs)))
                    cmd_pubs[r].put(codec.encode(cmd))
            else:
                time.sleep(0.005)
        assert answered == 20, f"only {answered} ticks answered; world exit code {proc.poll()}"
        assert not violations
        assert len(epochs) == 1 and 0 not in epochs  # one world, named
        time.sleep(0.3)
        truths = _drain(truth_sub, TruthFrame)
        seqs = [t.seq for t in truths]
        assert seqs[:21] == list(range(1, 22)) and max(seqs) == 21, str(seqs)  # never ahead of our answers
        moved = np.linalg.norm(truths[-1].poses[:, :2] - truths[0].poses[:, :2], axis=1)
        assert (moved > 0.3).all()
        err = w.sigterm()
        assert "stopped at tick 21" in err and "SIGTERM" in err
        assert "1 commands of an earlier world" in err


@pytest.mark.integration
def test_lockstep_goes_on_without_a_silent_agent_and_waits_for_it_again(tmp_path):
    """r2 is alive (its token is there) but answers tick 1 only: after the tick limit the world
    goes on without it, stops its robot and names it in the truth frames; once it answers
    again the world waits for it again."""
    limit_s = 1.5
    params = tmp_path / "params.toml"
    params.write_text(f"[world.process]\nlockstep_tick_limit_s = {limit_s}\n")
    robots = ROBOTS
    with _world_with_fake_agents("--lockstep", "--params", str(params)) as w:
        proc, scans, truth_sub, cmd_pubs = w.proc, w.scans, w.truth_sub, w.cmd_pubs
        latest = {r: 0 for r in robots}
        truths: list[TruthFrame] = []
        r2_silent_until = 40  # r1's answers; then r2 answers too
        answered = {r: 0 for r in robots}
        deadline = time.monotonic() + 60.0
        while answered["r1"] < 60 and time.monotonic() < deadline and proc.poll() is None:
            for r in robots:
                for scan in _drain(scans[r], LaserScan):
                    latest[r] = max(latest[r], scan.seq)
                    epoch = scan.epoch
            truths += _drain(truth_sub, TruthFrame)
            for r in robots:
                speaks = r == "r1" or latest[r] <= 1 or answered["r1"] >= r2_silent_until
                if speaks and latest[r] > answered[r]:
                    answered[r] = latest[r]
                    cmd = VelocityCommand(robot=r, seq=latest[r], v=0.4, w=0.3, epoch=epoch)
                    cmd_pubs[r].put(codec.encode(cmd))
            time.sleep(0.005)
        time.sleep(0.3)
        truths += _drain(truth_sub, TruthFrame)
        assert answered["r1"] == 60, f"only {answered['r1']} ticks; world exit code {proc.poll()}"
        excused = [t for t in truths if t.unanswered == ("r2",)]
        assert excused and excused[0].seq == 3  # tick 2 waited the limit for r2, tick 3 names it
        assert max(t.seq for t in excused) >= r2_silent_until - 1
        # while excused r2's robot stands: its last command (of tick 1) no longer drives it
        r2 = excused[0].robots.index("r2")
        assert np.allclose(excused[-1].poses[r2], excused[0].poses[r2])
        # once r2 answers again the frames name nobody, and the world never runs ahead of r2
        after = [t for t in truths if t.seq > excused[-1].seq]
        assert after and all(t.unanswered == () for t in after)
        assert max(t.seq for t in truths) <= answered["r2"] + 1
        err = w.sigterm()
        assert f"tick 2: r2 has not answered for {limit_s:g} s; going on without it" in err
        assert "r2 answers again" in err


@pytest.mark.integration
def test_a_holding_world_waits_at_each_snapshot_interval_for_its_release(tmp_path):
    """map_every_s 1: after tick 9 (0.9 s) the world holds; tick 10 comes only after the
    Release of tick 9, and a Release of another world's epoch releases nothing."""
    params = tmp_path / "params.toml"
    params.write_text("[run]\nmap_every_s = 1.0\n")
    with _world_with_fake_agents("--lockstep", "--hold-at-snapshots", "--params", str(params)) as w:
        release_pub = w.session.declare_publisher(w.keys.release)
        hold_sub = w.session.declare_subscriber(w.keys.hold, zenoh.handlers.FifoChannel(64))
        latest, answered, holds, epoch, seen_answered = 0, 0, [], None, set()
        released_at = {}  # the held tick -> the highest tick seen before its release
        deadline = time.monotonic() + 60.0
        while answered < 25 and time.monotonic() < deadline and w.proc.poll() is None:
            for r in ROBOTS:
                for scan in _drain(w.scans[r], LaserScan):
                    latest, epoch = max(latest, scan.seq), scan.epoch
            holds += [h for h in _drain(hold_sub, Hold) if h.seq not in released_at]
            seen_answered |= {h.answered for h in holds}
            if holds:
                h = holds.pop(0)
                release_pub.put(codec.encode(Release(h.seq, h.epoch ^ 1)))  # another world's: ignored
                time.sleep(0.5)  # the world must not go on meanwhile
                for r in ROBOTS:
                    latest = max([latest] + [scan.seq for scan in _drain(w.scans[r], LaserScan)])
                released_at[h.seq] = latest
                release_pub.put(codec.encode(Release(h.seq, h.epoch)))
            if latest > answered:
                answered = latest
                for r in ROBOTS:
                    w.cmd_pubs[r].put(codec.encode(VelocityCommand(r, answered, 0.2, 0.0, epoch=epoch)))
            time.sleep(0.005)
        assert answered >= 25, f"only {answered} ticks; world exit code {w.proc.poll()}"
        assert sorted(released_at)[:2] == [9, 19], released_at  # the last ticks of 0-1 s and 1-2 s
        assert seen_answered == {ROBOTS}  # every Hold names the agents that answered its tick
        assert all(seen == held for held, seen in released_at.items())  # nothing past a hold
        assert "holding at snapshot intervals" in w.sigterm()


@pytest.mark.integration
def test_free_running_world_stops_on_a_stop_message():
    with _world_with_fake_agents("--speed", "5") as w:
        stop_pub = w.session.declare_publisher(w.keys.stop)
        seqs, deadline = [], time.monotonic() + 60.0
        while len(seqs) < 10 and time.monotonic() < deadline and w.proc.poll() is None:
            seqs += [t.seq for t in _drain(w.truth_sub, TruthFrame)]
            time.sleep(0.01)
        assert len(seqs) >= 10 and seqs == sorted(seqs)
        stop_pub.put(codec.encode(Stop(reason="test over", now=True)))
        _, err = w.proc.communicate(timeout=15)
        assert w.proc.returncode == 0, err
        assert "Stop message: test over" in err


def test_in_flight_counts_frames_sent_on_the_tick():
    from protocol.messages import SentCount
    from worldsim.process import in_flight

    cmds = [
        VelocityCommand("r1", 7, 0.0, 0.0, (SentCount("r2", 3),), 2),
        VelocityCommand("r2", 7, 0.0, 0.0, (), 1),
        VelocityCommand("r3", 6, 0.0, 0.0, (SentCount("r1", 5),), 4),
    ]  # answers an older tick
    got = in_flight(cmds, 7, ["r1", "r2", "r3"])
    assert got == {"r1": {"r2": 1}, "r2": {"r1": 5}, "r3": {"r1": 2, "r2": 1}}


class _Sample:
    """What the world's callbacks read of a zenoh sample: its payload's bytes."""

    def __init__(self, data: bytes):
        self.payload = type("Payload", (), {"to_bytes": lambda _self: data})()


def test_a_holding_world_goes_on_only_with_every_world_command_its_release_counts():
    from protocol.messages import LinkFault, Spawn

    inputs = process.Inputs(ROBOTS, logged_bad_messages=0, epoch=7)
    on_fault, on_spawn = inputs.on_world_command(LinkFault), inputs.on_world_command(Spawn)
    fault = LinkFault(1, "cut", ("r1",), ("r2",), 1.0, 2.0, 5.0)
    on_fault(_Sample(codec.encode(fault)))
    on_fault(_Sample(codec.encode(fault)))  # a repeat is dropped
    on_fault(_Sample(b"\x93garbage"))  # counted, never raised
    inputs.on_release(_Sample(codec.encode(Release(9, 7, commands=2))))
    assert not inputs.released_past(9)  # command 2 is not here yet
    spawn = Spawn(2, "r3", (1.0, 2.0, 0.0))
    on_spawn(_Sample(codec.encode(spawn)))
    assert inputs.released_past(9) and not inputs.released_past(10)
    assert inputs.take_world_commands() == [fault, spawn] and inputs.take_world_commands() == []
    assert inputs.bad_messages == 1
