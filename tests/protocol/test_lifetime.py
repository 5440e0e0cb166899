"""Lifelines: a process followed by its liveliness token is lost only after having been seen
and then gone for the whole limit."""

import os

from protocol.lifetime import Lifeline, ParentWatch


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
    watch = ParentWatch()
    assert watch.parent_pid == os.getppid() and not watch.gone()


def test_a_child_whose_orderly_stop_hangs_still_ends_after_its_parent_dies(tmp_path):
    """A child that ignores SIGTERM (its stop hangs) and whose parent is killed: the
    backstop ends it ``exit_after_s`` later. The middle process is this test's, ended by pid."""
    import signal
    import subprocess
    import sys
    import time

    pid_file = tmp_path / "child.pid"
    child = (
        "import os, signal, time, sys\n"
        "from protocol.lifetime import ParentWatch\n"
        "signal.signal(signal.SIGTERM, signal.SIG_IGN)\n"
        "ParentWatch(exit_after_s=1.0, poll_s=0.1).start()\n"
        f"open({str(pid_file)!r}, 'w').write(str(os.getpid()))\n"
        "time.sleep(60)\n"
    )
    middle = (
        f"import subprocess, sys, time\nsubprocess.Popen([sys.executable, '-c', {child!r}])\ntime.sleep(60)\n"
    )
    env = {**os.environ, "PYTHONPATH": str(__import__("pathlib").Path(__file__).resolve().parents[2])}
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
