"""A page in a real headless browser with the network off but for what a test allows (a
page opened from disk, or a live page on loopback): Debian's chromium driven by Playwright
(``executable_path``, no browser download).

Where chromium or Playwright is missing the test skips with a one-line reason, except under
CI=true, where it fails: .ci/run installs both, so a skip there would hide a broken install.
"""

from __future__ import annotations

import os
import shutil
import signal
import time
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import pytest

CHROMIUM_NAMES = ("chromium", "chromium-browser")
# no name resolves (but 127.0.0.1, a live page's address) and any request that still goes out
# goes to a closed loopback port (chromium never proxies loopback)
NO_NETWORK_ARGS = ("--host-resolver-rules=MAP * ~NOTFOUND, EXCLUDE 127.0.0.1", "--proxy-server=127.0.0.1:9")
GRACE_S = 3.0


def _unavailable(reason: str):
    if os.environ.get("CI") == "true":
        pytest.fail(f"{reason} (under CI=true the browser tests must run: .ci/run installs it)")
    pytest.skip(reason)


def chromium_path() -> str:
    found = next((p for p in map(shutil.which, CHROMIUM_NAMES) if p), None)
    if found is None:
        _unavailable("no chromium on PATH (apt-get install chromium)")
    return found


def _children_of(pid: int, skip: frozenset = frozenset()) -> set[int]:
    """Every live descendant of ``pid`` (from /proc), not looking below the processes in
    ``skip`` (the test's own others, e.g. a run whose agents start while the browser does)."""
    parents = {}
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                stat = (entry / "stat").read_text()
            except OSError:
                continue
            fields = stat.rsplit(")", 1)[1].split()
            if fields[0] != "Z":
                parents[int(entry.name)] = int(fields[1])
    out, frontier = set(), {pid}
    while frontier:
        frontier = {child for child, parent in parents.items() if parent in frontier - skip} - out
        out |= frontier
    return out


def _stop(pids: set[int]) -> None:
    """SIGTERM, then SIGKILL after ``GRACE_S`` to whatever of ``pids`` still lives."""
    for sig in (signal.SIGTERM, signal.SIGKILL):
        for pid in pids:
            try:
                os.kill(pid, sig)
            except ProcessLookupError:
                pass
        deadline = time.monotonic() + GRACE_S
        while time.monotonic() < deadline and pids & _children_of(os.getpid()):
            time.sleep(0.05)
        pids = pids & _children_of(os.getpid())
        if not pids:
            return


@dataclass
class Opened:
    sections: list[str]  # the ids of the page's <section>s, in order
    images: list[dict]  # per <img>: its figure's name, complete, naturalWidth, naturalHeight
    data: dict  # the page's inline JSON block, parsed by the browser
    requests: list[str]  # every request that tried the network (aborted)
    left_behind: set[int]  # processes the browser left (stopped by pid)


@dataclass
class Browsing:
    page: object  # playwright's Page
    requests: list[str]  # every request that was refused (aborted)
    left_behind: set[int]  # processes the browser left (stopped by pid), once it is closed


@contextmanager
def browsing(allowed, offline: bool = True, viewport=(1200, 900)):
    """A page of headless chromium in which only the requests whose URL ``allowed(url)``
    go out; every other is recorded and refused. ``offline``: no network at all (a file)."""
    executable = chromium_path()
    try:
        from playwright.sync_api import sync_playwright
    except ImportError:
        _unavailable("playwright is not installed (pip install -e '.[test]')")
    before = _children_of(os.getpid())
    out = Browsing(None, [], set())

    def refuse_network(route):
        if allowed(route.request.url):
            route.continue_()
        else:
            out.requests.append(route.request.url)
            route.abort()

    try:
        with sync_playwright() as p:
            browser = p.chromium.launch(executable_path=executable, args=list(NO_NETWORK_ARGS))
            try:
                size = {"width": viewport[0], "height": viewport[1]}
                context = browser.new_context(offline=offline, viewport=size)
                context.route("**/*", refuse_network)
                out.page = context.new_page()
                yield out
            finally:
                browser.close()
    finally:
        out.left_behind = _children_of(os.getpid(), skip=frozenset(before)) - before
        _stop(out.left_behind)


def open_offline(page_file: Path, screenshot: Path | None = None) -> Opened:
    """Load ``page_file`` (file://) in headless chromium, offline, and read what it shows."""
    page_url = page_file.resolve().as_uri()
    with browsing(lambda url: url == page_url) as b:  # only the page's own file loads
        page = b.page
        page.goto(page_url, wait_until="load")
        opened = Opened(
            sections=page.evaluate("[...document.querySelectorAll('section')].map(s => s.id)"),
            images=page.evaluate(
                "[...document.images].map(i => ({figure: i.closest('figure')?.dataset.figure,"
                " complete: i.complete, width: i.naturalWidth, height: i.naturalHeight}))"
            ),
            data=page.evaluate("JSON.parse(document.getElementById('data').textContent)"),
            requests=b.requests,
            left_behind=set(),
        )
        if screenshot is not None:
            page.screenshot(path=str(screenshot))
    opened.left_behind = b.left_behind
    return opened
