"""A process's lifetime bound to those it depends on, so that no child outlives the run
that started it, however that run ends (``kill -9`` included).

``ParentWatch.start()`` asks the kernel to send SIGTERM when the parent dies (Linux
``PR_SET_PDEATHSIG``, through libc's ``prctl``); ``gone()`` says whether the parent has died
(the parent may die before the request, and other kernels have no such request: the shells
poll it in their loops). The parent passes its own pid on the child's command line
(``--exit-with-parent=PID``, ``exit_with_parent_argv``), so a child whose parent died while
it was starting sees it gone at once instead of taking init for its parent. A backstop
thread ends the process outright ``exit_after_s`` after the parent's death, should its
orderly stop hang (e.g. in closing a zenoh session whose peers are gone). ``Lifeline``
follows a process on another host, by its liveliness token.

A process stopped by a signal takes it as ``StopSignal`` does, and a child that has not
stopped within its grace is asked for its threads' stacks (``STACKS_SIGNAL``, answered by
``faulthandler`` once ``dump_stacks_on_request`` ran) before its SIGKILL: its log says where
it hung.
"""

from __future__ import annotations

import argparse
import ctypes
import ctypes.util
import faulthandler
import os
import signal
import sys
import threading
import time

PR_SET_PDEATHSIG = 1  # linux/prctl.h
STACKS_SIGNAL = signal.SIGUSR1  # asks a process for every thread's stack (on its stderr)


def dump_stacks_on_request() -> None:
    """Write every thread's stack to the process's own stderr (a child's log; not a
    replaced ``sys.stderr``, which may have no file descriptor) on ``STACKS_SIGNAL``.
    faulthandler answers from C, so even a process whose main thread is stuck does."""
    faulthandler.register(STACKS_SIGNAL, file=sys.__stderr__, all_threads=True)


class StopSignal:
    """A SIGTERM / SIGINT handler that only records the signal's name (``name``, None until
    one came): a Python handler runs in the main thread between two bytecodes, so one that
    takes a lock (``threading.Event.set``) deadlocks when it interrupts the main thread
    holding that lock (inside the same event's ``wait`` or ``clear``). The loops poll it."""

    def __init__(self):
        self.name: str | None = None
        self._before: dict = {}  # the handlers it replaced

    def __call__(self, signum, frame) -> None:
        self.name = signal.Signals(signum).name

    def install(self, signals=(signal.SIGTERM, signal.SIGINT)) -> StopSignal:
        """Take ``signals`` (only the main thread can: ValueError elsewhere); returns self."""
        self._before = {s: signal.signal(s, self) for s in signals}
        return self

    def restore(self) -> None:
        """Give the signals back to the handlers it replaced."""
        for s, handler in self._before.items():
            signal.signal(s, handler)
        self._before = {}


def add_exit_with_parent_argument(p: argparse.ArgumentParser) -> None:
    """``--exit-with-parent[=PID]``: the pid of the process that started this one (without a
    value, this process's parent as it starts)."""
    p.add_argument(
        "--exit-with-parent",
        nargs="?",
        type=int,
        const=0,
        metavar="PID",
        help="stop when the process that started this one (PID, default the parent) dies "
        "(an orchestrator asks it of its fleet, a bench of its runs)",
    )


def exit_with_parent_argv() -> list[str]:
    """The flag by which a child started by this process stops when this process dies."""
    return [f"--exit-with-parent={os.getpid()}"]


def parent_watch_of(args, **watch) -> ParentWatch | None:
    """The started watch that ``--exit-with-parent`` asks for (``watch``: ``ParentWatch``'s
    timing), else None."""
    if args.exit_with_parent is None:
        return None
    return ParentWatch(args.exit_with_parent or os.getppid(), **watch).start()


class ParentWatch:
    def __init__(self, parent_pid: int, exit_after_s: float = 3.0, poll_s: float = 0.5):
        self.parent_pid = parent_pid
        self.exit_after_s, self.poll_s = exit_after_s, poll_s  # s of wall time

    def start(self) -> ParentWatch:
        """Ask for SIGTERM at the parent's death (where the kernel can) and start the backstop
        thread; returns self."""
        if sys.platform.startswith("linux"):
            libc = ctypes.CDLL(ctypes.util.find_library("c"), use_errno=True)
            libc.prctl(PR_SET_PDEATHSIG, int(signal.SIGTERM), 0, 0, 0)
        threading.Thread(target=self._backstop, name="parent-watch", daemon=True).start()
        return self

    def _backstop(self) -> None:
        while not self.gone():
            time.sleep(self.poll_s)
        time.sleep(self.exit_after_s)  # the orderly stop's time
        os._exit(1)

    def gone(self) -> bool:
        """Whether the parent this process was started by has died (its parent is another)."""
        return os.getppid() != self.parent_pid


class Lifeline:
    """A process this one depends on, seen through its liveliness token (``on_change`` from
    the token's subscriber): ``lost`` once it has been gone ``limit_s`` after having been seen.
    One never seen is not lost (it may not have started yet). Thread-safe; times in s of a
    monotonic clock passed in."""

    def __init__(self, name: str, limit_s: float):
        self.name, self.limit_s = name, limit_s
        self._lock = threading.Lock()
        self._present = False
        self._gone_since_s: float | None = None

    def on_change(self, present: bool, now_s: float) -> None:
        with self._lock:
            self._present = present
            self._gone_since_s = None if present else now_s

    @property
    def present(self) -> bool:
        with self._lock:
            return self._present

    def lost(self, now_s: float) -> bool:
        with self._lock:
            return self._gone_since_s is not None and now_s - self._gone_since_s >= self.limit_s


INCARNATION_LOW_BITS = 24  # the bits unique to one start, below its generation


def new_incarnation(generation: int, unique: int) -> int:
    """An agent process start's incarnation: its ``generation`` (a later start has a larger
    one: the orchestrator counts starts; a start by hand takes the wall-clock second) above
    ``unique``, 24 bits drawn for the start. So incarnations order starts, and two starts of
    one robot never share one."""
    if not (isinstance(generation, int) and 0 <= generation < 2 ** (62 - INCARNATION_LOW_BITS)):
        raise ValueError(f"incarnation generation must be an integer in [0, 2^38), got {generation!r}")
    if not (isinstance(unique, int) and 0 <= unique < 2**INCARNATION_LOW_BITS):
        raise ValueError(f"incarnation bits must be an integer in [0, 2^24), got {unique!r}")
    return (generation << INCARNATION_LOW_BITS) | unique


def incarnation_by_hand() -> int:
    """The incarnation of a start nobody numbered: the wall-clock second, random bits."""
    return new_incarnation(int(time.time()), int.from_bytes(os.urandom(3), "big"))


def fresh_id() -> int:
    """A process start's id (a world epoch, an agent incarnation): 62 random bits from the
    OS, never 0 and never derived from the run's seed, so restarts never repeat one."""
    while (n := int.from_bytes(os.urandom(8), "big") >> 2) == 0:
        pass
    return n
