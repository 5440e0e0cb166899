"""Helpers for tests that start real processes talking zenoh on loopback."""

import os
import signal
import subprocess
import sys
import time

import pytest


def pid_alive(pid: int) -> bool:
    """True if ``pid`` is a live (non-zombie) process."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().split(")")[-1].split()[0] != "Z"
    except FileNotFoundError:
        return False


class Procs:
    """Processes a test started; the fixture ends whatever is left, by pid."""

    def __init__(self):
        self.procs: list[subprocess.Popen] = []

    def start(self, *args, **kw) -> subprocess.Popen:
        kw.setdefault("stdin", subprocess.DEVNULL)
        p = subprocess.Popen([sys.executable, *args], env=dict(os.environ, PYTHONUNBUFFERED="1"), **kw)
        self.procs.append(p)
        return p

    def stop_all(self, grace_s: float = 5.0) -> None:
        for p in self.procs:
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
        deadline = time.monotonic() + grace_s
        for p in self.procs:
            try:
                p.wait(timeout=max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait(timeout=5)


@pytest.fixture
def procs():
    p = Procs()
    try:
        yield p
    finally:
        p.stop_all()
