"""A child process's lifetime bound to its parent's, so that no child outlives the run that
started it, however that run ends (``kill -9`` included).

``ParentWatch.start()`` asks the kernel to send SIGTERM when the parent dies (Linux
``PR_SET_PDEATHSIG``, through libc's ``prctl``) and remembers the parent's pid; ``gone()``
says whether the parent has died since (the parent may die before the request, and other
kernels have no such request: the shells poll it in their loops).
"""

from __future__ import annotations

import ctypes
import ctypes.util
import os
import signal
import sys

PR_SET_PDEATHSIG = 1  # linux/prctl.h


class ParentWatch:
    def __init__(self):
        self.parent_pid = os.getppid()

    def start(self) -> ParentWatch:
        """Ask for SIGTERM at the parent's death (where the kernel can); returns self."""
        if sys.platform.startswith("linux"):
            libc = ctypes.CDLL(ctypes.util.find_library("c"), use_errno=True)
            libc.prctl(PR_SET_PDEATHSIG, int(signal.SIGTERM), 0, 0, 0)
        return self

    def gone(self) -> bool:
        """Whether the parent this process started under has died (its parent is now another)."""
        return os.getppid() != self.parent_pid
