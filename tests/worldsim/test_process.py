"""The world process over real zenoh on loopback, with the test acting as the agents."""

import argparse
import os
import signal
import subprocess
import sys
import time
import uuid
from pathlib import Path

import numpy as np
import pytest
import zenoh

from protocol import codec
from protocol.keys import Keys
from protocol.messages import LaserScan, Stop, TruthFrame, VelocityCommand
from protocol.net import locators, open_session
from worldsim import process

ROOT = Path(__file__).resolve().parents[2]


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


def test_without_agents_the_ready_timeout_names_the_missing(capsys):
    code = process.run(
        _args(world="area1", robots=2, run=f"t{uuid.uuid4().hex[:8]}", ready_timeout=0.5, await_observer=True)
    )
    assert code == 1
    assert "no liveliness token from: r1, r2, observer" in capsys.readouterr().err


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


@pytest.mark.integration
def test_lockstep_world_waits_for_every_agent_and_stops_on_sigterm():
    keys = Keys(f"t{uuid.uuid4().hex[:10]}")
    robots = ("r1", "r2")
    session = open_session(listen=["tcp/127.0.0.1:0"])
    proc = None
    try:
        scans = {r: session.declare_subscriber(keys.scan(r), zenoh.handlers.FifoChannel(256)) for r in robots}
        truth_sub = session.declare_subscriber(keys.truth, zenoh.handlers.FifoChannel(256))
        cmd_pubs = {
            r: session.declare_publisher(keys.cmd(r), congestion_control=zenoh.CongestionControl.BLOCK)
            for r in robots
        }
        proc = _start_world(locators(session)[0], keys.run, "--lockstep")
        tokens = [session.liveliness().declare_token(keys.alive(r)) for r in robots]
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
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=15)
        assert proc.returncode == 0, err
        assert "stopped at tick 21" in err and "SIGTERM" in err
        assert "1 commands of an earlier world" in err
        for t in tokens:
            t.undeclare()
    finally:
        if proc is not None and proc.poll() is None:
            os.kill(proc.pid, signal.SIGKILL)
            proc.wait(timeout=10)
        session.close()


@pytest.mark.integration
def test_free_running_world_stops_on_a_stop_message():
    keys = Keys(f"t{uuid.uuid4().hex[:10]}")
    session = open_session(listen=["tcp/127.0.0.1:0"])
    proc = None
    try:
        truth_sub = session.declare_subscriber(keys.truth, zenoh.handlers.FifoChannel(1024))
        stop_pub = session.declare_publisher(keys.stop)
        proc = _start_world(locators(session)[0], keys.run, "--speed", "5")
        tokens = [session.liveliness().declare_token(keys.alive(r)) for r in ("r1", "r2")]
        seqs, deadline = [], time.monotonic() + 60.0
        while len(seqs) < 10 and time.monotonic() < deadline and proc.poll() is None:
            seqs += [t.seq for t in _drain(truth_sub, TruthFrame)]
            time.sleep(0.01)
        assert len(seqs) >= 10 and seqs == sorted(seqs)
        stop_pub.put(codec.encode(Stop(reason="test over", now=True)))
        _, err = proc.communicate(timeout=15)
        assert proc.returncode == 0, err
        assert "Stop message: test over" in err
        for t in tokens:
            t.undeclare()
    finally:
        if proc is not None and proc.poll() is None:
            os.kill(proc.pid, signal.SIGKILL)
            proc.wait(timeout=10)
        session.close()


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
