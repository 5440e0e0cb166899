"""Child processes of a run: started with subprocess (never fork after zenoh is open),
stopped with SIGTERM then SIGKILL after a grace period, and only by their own pid."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

from protocol.lifetime import STACKS_SIGNAL, exit_with_parent_argv

STACKS_WAIT_S = 0.5  # wall s a child has to write its stacks before its SIGKILL


@dataclass
class Child:
    name: str
    argv: list[str]
    log_path: Path
    proc: subprocess.Popen | None = None
    exit_code: int | None = None
    _log: object = field(default=None, repr=False)

    @property
    def pid(self) -> int | None:
        return self.proc.pid if self.proc else None

    def start(self) -> None:
        self.log_path.parent.mkdir(parents=True, exist_ok=True)
        self._log = open(self.log_path, "wb")
        # One BLAS thread per process: the products here are tiny, and a fleet shares 2 cores.
        env = {"OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1", **os.environ, "PYTHONUNBUFFERED": "1"}
        self.proc = subprocess.Popen(
            self.argv,
            stdin=subprocess.DEVNULL,
            stdout=self._log,
            stderr=subprocess.STDOUT,
            env=env,
            start_new_session=True,
        )

    def poll(self) -> int | None:
        if self.proc is not None and self.exit_code is None:
            self.exit_code = self.proc.poll()
        return self.exit_code

    def last_lines(self, n: int = 3) -> str:
        try:
            lines = self.log_path.read_text(errors="replace").strip().splitlines()
        except OSError:
            return ""
        return " | ".join(line.strip() for line in lines[-n:])

    def close_log(self) -> None:
        if self._log is not None:
            self._log.close()
            self._log = None


def python_module(module: str, *args: str) -> list[str]:
    return [sys.executable, "-m", module, *args]


def run_command(*args: str) -> list[str]:
    """The command line of a ``clusterslam run`` that this process (a bench) starts with
    ``args``: it stops, and stops its fleet, when this process dies, however it dies."""
    return python_module("orchestrator.cli", "run", *args, *exit_with_parent_argv())


def stop_children(children: list[Child], grace_s: float) -> None:
    """SIGTERM every live child, wait up to ``grace_s``, then SIGKILL what is left."""
    for c in children:
        if c.proc is not None and c.poll() is None:
            _signal(c, signal.SIGTERM)
    deadline = time.monotonic() + grace_s
    for c in children:
        if c.proc is None:
            continue
        try:
            c.proc.wait(timeout=max(0.0, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            _kill_with_stacks(c, grace_s)
        c.poll()
        c.close_log()


def _kill_with_stacks(c: Child, grace_s: float) -> None:
    """SIGKILL a child still running ``grace_s`` after its SIGTERM, its threads' stacks first
    asked into its log (``STACKS_SIGNAL``; our processes answer it, ``dump_stacks_on_request``)."""
    if c._log is not None:
        c._log.write(f"[still running {grace_s:g} s after SIGTERM: its stacks, then SIGKILL]\n".encode())
        c._log.flush()
    _signal(c, STACKS_SIGNAL)
    try:
        c.proc.wait(timeout=STACKS_WAIT_S)
    except subprocess.TimeoutExpired:
        pass
    _signal(c, signal.SIGKILL)
    c.proc.wait(timeout=5.0)


def _signal(c: Child, sig: int) -> None:
    try:
        os.kill(c.proc.pid, sig)
    except ProcessLookupError:
        pass
