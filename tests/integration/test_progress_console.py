"""The console of a real short lockstep run: piped, the committed merge is a line naming
its robots, with no carriage return anywhere; on a terminal (a pty), the progress line
redraws in place while the story lines stay."""

import fcntl
import os
import re
import select
import struct
import subprocess
import termios
import time
import tty

import pytest

from orchestrator.progress import ERASE_LINE

pytestmark = pytest.mark.integration

COLUMNS = 120


def _cmd(out):
    return ["-m", "orchestrator.cli", "run", "--world", "area1", "--robots", "2", "--seed", "1"] + [
        "--lockstep",
        "--max-sim-time",
        "60",
        "--out",
        str(out),
    ]


def test_piped_run_tells_the_merge_in_plain_lines(tmp_path, procs):
    p = procs.start(*_cmd(tmp_path / "run"), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    stdout, stderr = p.communicate(timeout=300)
    assert p.returncode in (0, 3), stderr[-3000:]
    merge = re.search(
        r"^merge committed: r1 \+ r2 at sim \d+\.\d s \(reported by r[12]\); "
        r"error \d+\.\d{3} m, \d+\.\d{2} deg vs start poses$",
        stderr,
        re.M,
    )
    assert merge, stderr[-3000:]
    assert re.search(r"^clusters at sim \d+\.\d s: r1\+r2$", stderr, re.M), stderr[-3000:]
    assert re.search(r"^\[wall +\d+\.\d s\] sim", stderr, re.M)
    assert "\r" not in stdout and "\r" not in stderr and ERASE_LINE not in stderr


def test_terminal_run_redraws_the_progress_line_in_place(tmp_path, procs):
    master, slave = os.openpty()
    try:
        tty.setraw(slave)  # no output processing: the bytes as the run wrote them
        fcntl.ioctl(slave, termios.TIOCSWINSZ, struct.pack("HHHH", 40, COLUMNS, 0, 0))
        p = procs.start(*_cmd(tmp_path / "run"), stdout=slave, stderr=slave)
        os.close(slave)
        slave = None
        data, deadline = b"", time.monotonic() + 300
        while time.monotonic() < deadline:
            ready, _, _ = select.select([master], [], [], 0.5)
            if ready:
                try:
                    chunk = os.read(master, 65536)
                except OSError:  # EIO: every writer of the slave end has closed it
                    break
                if not chunk:
                    break
                data += chunk
            elif p.poll() is not None:
                break
        p.wait(timeout=30)
    finally:
        os.close(master)
        if slave is not None:
            os.close(slave)
    text = data.decode(errors="replace")
    assert p.returncode in (0, 3), text[-3000:]
    lines = text.split("\n")
    # the progress line is drawn over in place: a frame is followed on its own line by a carriage
    # return (the next frame, or a story line written over it), never by a line feed
    redrawn = [line for line in lines if re.search(r"\[wall[^\r]*\r", line)]
    assert redrawn, text[-3000:]
    line_fed = [line for line in lines if re.search(r"\[wall[^\r]*$", line)]
    assert len(line_fed) <= 1, text[-3000:]  # the last frame only, the summary below it
    frames = [f.replace(ERASE_LINE, "") for line in lines for f in line.split("\r") if f.startswith("[wall")]
    assert frames and all(len(f) < COLUMNS for f in frames)  # cut to the terminal: it never wraps
    # the story lines stay as lines of their own, the summary below the last frame
    erased = re.escape(ERASE_LINE)  # the frame on screen erased, the story line written over it
    assert any(re.search(rf"\r{erased}merge committed: r1 \+ r2 at sim [^\r]*$", ln) for ln in lines), text
    assert any(line.startswith("run finished") for line in lines), text[-3000:]
