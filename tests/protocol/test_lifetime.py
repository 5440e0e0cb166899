"""Lifelines: a process followed by its liveliness token is lost only after having been seen
and then gone for the whole limit. Parent watches: a child ends when the process that started
it dies, even when that happened while the child was starting."""

import argparse
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

from protocol.lifetime import Lifeline, ParentWatch, StopSignal, add_exit_with_parent_argument

REPO = Path(__file__).resolve().parents[2]


def test_a_process_never_seen_is_not_lost():
    line = Lifeline("world", 4.0)
    assert not line.present and not line.lost(1e9)


def test_lost_once_gone_for_the_limit_and_found_again_when_back():
    line = Lifeline("world", 4.0)
    line.on_change(True, 10.0)
    assert line.present and not line.lost(100.0)
    line.on_change(False, 20.0)
    assert not line.present
    assert not line.lost(23.9)
    assert line.lost(24.0)
    line.on_change(True, 25.0)  # a restarted world
    assert not line.lost(100.0)


def test_the_parent_of_a_live_process_is_not_gone():
    assert not ParentWatch(os.getppid()).gone()


def test_a_parent_other_than_the_one_this_process_has_is_gone():
    """The pid passed is the starter's: when this process's parent is another, the starter
    died before the watch was built (the child was reparented)."""
    assert ParentWatch(os.getpid()).gone()


def test_exit_with_parent_takes_the_starter_s_pid_or_defaults_to_the_parent():
    p = argparse.ArgumentParser()
    add_exit_with_parent_argument(p)
    assert p.parse_args([]).exit_with_parent is None
    assert p.parse_args(["--exit-with-parent"]).exit_with_parent == 0  # this process's parent
    assert p.parse_args(["--exit-with-parent=4242"]).exit_with_parent == 4242


def test_a_child_whose_parent_died_while_it_started_still_ends(tmp_path):
    """The starter passes its pid and exits before the child builds its watch (as an agent
    does after opening its session): the child sees the starter gone and ends, instead of
    taking init for its parent. The child is this test's, ended by pid."""
    pid_file = tmp_path / "child.pid"
    child = (
        "import argparse, os, time\n"
        "from protocol.lifetime import add_exit_with_parent_argument, parent_watch_of\n"
        "p = argparse.ArgumentParser(); add_exit_with_parent_argument(p)\n"
        "args = p.parse_args()\n"
        f"open({str(pid_file)!r}, 'w').write(str(os.getpid()))\n"
        "time.sleep(1.5)\n"  # the starter is gone by now
        "watch = parent_watch_of(args)\n"
        "deadline = time.monotonic() + 60\n"
        "while not watch.gone() and time.monotonic() < deadline:\n"
        "    time.sleep(0.05)\n"
    )
    starter = (
        "import subprocess, sys\n"
        "from protocol.lifetime import exit_with_parent_argv\n"
        f"subprocess.Popen([sys.executable, '-c', {child!r}, *exit_with_parent_argv()])\n"
    )
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    subprocess.run([sys.executable, "-c", starter], env=env, timeout=30, check=True)
    deadline = time.monotonic() + 20
    while not (pid_file.exists() and pid_file.read_text()) and time.monotonic() < deadline:
        time.sleep(0.05)
    pid = int(pid_file.read_text())
    try:
        deadline = time.monotonic() + 15
        while _alive(pid) and time.monotonic() < deadline:
            time.sleep(0.05)
        assert not _alive(pid)
    finally:
        if _alive(pid):
            os.kill(pid, signal.SIGKILL)


def test_a_child_whose_orderly_stop_hangs_still_ends_after_its_parent_dies(tmp_path):
    """A child that ignores SIGTERM (its stop hangs) and whose parent is killed: the
    backstop ends it ``exit_after_s`` later. The middle process is this test's, ended by pid."""
    pid_file = tmp_path / "child.pid"
    child = (
        "import os, signal, time, sys\n"
        "from protocol.lifetime import ParentWatch\n"
        "signal.signal(signal.SIGTERM, signal.SIG_IGN)\n"
        "ParentWatch(os.getppid(), exit_after_s=1.0, poll_s=0.1).start()\n"
        f"open({str(pid_file)!r}, 'w').write(str(os.getpid()))\n"
        "time.sleep(60)\n"
    )
    middle = (
        f"import subprocess, sys, time\nsubprocess.Popen([sys.executable, '-c', {child!r}])\ntime.sleep(60)\n"
    )
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    parent = subprocess.Popen([sys.executable, "-c", middle], env=env)
    try:
        deadline = time.monotonic() + 20
        while not (pid_file.exists() and pid_file.read_text()) and time.monotonic() < deadline:
            time.sleep(0.05)
        pid = int(pid_file.read_text())
        parent.kill()
        parent.wait(timeout=10)
        deadline = time.monotonic() + 10
        while _alive(pid) and time.monotonic() < deadline:
            time.sleep(0.05)
        assert not _alive(pid)
    finally:
        if parent.poll() is None:
            parent.kill()
        if pid_file.exists() and pid_file.read_text() and _alive(int(pid_file.read_text())):
            os.kill(int(pid_file.read_text()), signal.SIGKILL)


def _alive(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().split()[2] != "Z"
    except OSError:
        return False


def test_a_stop_signal_records_the_signal_and_gives_it_back(tmp_path):
    """The handler only records the signal's name (it takes no lock), and ``restore`` gives
    the signal back to the handler it replaced."""
    seen = []
    before = signal.signal(signal.SIGUSR2, lambda *_: seen.append("before"))
    try:
        stop = StopSignal().install((signal.SIGUSR2,))
        assert stop.name is None
        os.kill(os.getpid(), signal.SIGUSR2)
        deadline = time.monotonic() + 5
        while stop.name is None and time.monotonic() < deadline:
            time.sleep(0.01)
        assert stop.name == "SIGUSR2" and not seen
        stop.restore()
        os.kill(os.getpid(), signal.SIGUSR2)
        deadline = time.monotonic() + 5
        while not seen and time.monotonic() < deadline:
            time.sleep(0.01)
        assert seen == ["before"]
    finally:
        signal.signal(signal.SIGUSR2, before)
