"""Children stopped by their pid: SIGTERM, then, for one still running after its grace, its
threads' stacks into its log and SIGKILL."""

import os
import signal
import sys
import time
from pathlib import Path

from orchestrator.processes import Child, stop_children

REPO = Path(__file__).resolve().parents[2]


def _child(tmp_path: Path, name: str, code: str) -> Child:
    """A child running ``code`` with this checkout importable, started and ready (it wrote
    its ready file)."""
    ready = tmp_path / f"{name}.ready"
    prelude = f"import sys; sys.path.insert(0, {str(REPO)!r})\n"
    child = Child(
        name,
        [
            sys.executable,
            "-c",
            prelude
            + code
            + f"\nopen({str(ready)!r}, 'w').close()\nwhile True: __import__('time').sleep(0.05)\n",
        ],
        tmp_path / f"{name}.log",
    )
    child.start()
    deadline = time.monotonic() + 20
    while not ready.exists() and time.monotonic() < deadline:
        time.sleep(0.02)
    assert ready.exists(), child.log_path.read_text()
    return child


def test_a_child_that_stops_on_sigterm_exits_cleanly_and_leaves_no_stacks(tmp_path):
    child = _child(
        tmp_path, "good", "import signal, sys\nsignal.signal(signal.SIGTERM, lambda *_: sys.exit(0))"
    )
    try:
        stop_children([child], grace_s=5.0)
        assert child.exit_code == 0
        assert "SIGKILL" not in child.log_path.read_text()
    finally:
        if child.poll() is None:
            os.kill(child.pid, signal.SIGKILL)  # this test's child


def test_a_child_hung_past_its_grace_leaves_its_stacks_in_its_log_before_its_sigkill(tmp_path):
    code = (
        "import signal, threading\n"
        "from protocol.lifetime import dump_stacks_on_request\n"
        "dump_stacks_on_request()\n"
        "signal.signal(signal.SIGTERM, signal.SIG_IGN)\n"
        "def stuck_in_a_named_function():\n"
        "    threading.Event().wait()\n"
        "threading.Thread(target=stuck_in_a_named_function, daemon=True).start()"
    )
    child = _child(tmp_path, "hung", code)
    try:
        stop_children([child], grace_s=0.5)
        assert child.exit_code == -signal.SIGKILL
        log = child.log_path.read_text()
        assert "still running 0.5 s after SIGTERM" in log, log
        assert "stuck_in_a_named_function" in log, log  # the other thread's stack too
    finally:
        if child.poll() is None:
            os.kill(child.pid, signal.SIGKILL)  # this test's child
