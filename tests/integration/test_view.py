"""`clusterslam run --view` on a short real lockstep run, its page in headless chromium:
the merge shows in the timeline with its evidence, the cluster's merged map is drawn, the
page keeps updating; `clusterslam view --run RUN_DIR` beside the same run serves the fleet's
state and maps too and ends once the fleet is gone; the run's server goes with the run."""

import json
import re
import time
import urllib.error
import urllib.request

import pytest

from orchestrator.run import EXIT_NOT_COMPLETED
from tests.harness.browser import browsing
from tests.harness.simlog import record_log
from tests.integration.conftest import Procs

pytestmark = pytest.mark.integration

# area1, 2 robots: the first merge at sim 46.9 s; slowed to watch it (the same run, only slower)
RUN = ["--robots", "2", "--seed", "1", "--max-sim-time", "70", "--until-coverage", "1"]
RUN += ["--lockstep-max-speed", "4"]
URL_RE = re.compile(r"view: (http://127\.0\.0\.1:\d+/)")
START_S = 60.0  # wall s for a process to print its page's address
MERGE_S = 90.0  # wall s for the merge to show (a loaded machine runs lockstep slower)


def _url_of(log, proc, deadline) -> str:
    while time.monotonic() < deadline:
        found = URL_RE.search(log.read_text())
        if found:
            return found.group(1)
        assert proc.poll() is None, log.read_text()[-2000:]
        time.sleep(0.1)
    raise AssertionError(f"no page address printed: {log.read_text()[-2000:]}")


def _show_frame(page, frame: str, min_px: int, timeout_s: float) -> None:
    """Choose ``frame`` once the page offers it and wait until its map is drawn, more than
    ``min_px`` wide and tall."""
    page.wait_for_function(
        f"[...document.querySelectorAll('#frame option')].some(o => o.value === '{frame}')",
        timeout=timeout_s * 1000,
    )
    page.select_option("#frame", frame)
    page.wait_for_function(
        f"window.viewDrawn.frame === '{frame}' && window.viewDrawn.map !== null"
        f" && window.viewDrawn.mapWidth > {min_px} && window.viewDrawn.mapHeight > {min_px}",
        timeout=timeout_s * 1000,
    )


def _get(url, timeout=10):
    with urllib.request.urlopen(url, timeout=timeout) as r:
        return r.status, r.read()


@pytest.fixture(scope="module")
def live(tmp_path_factory):
    """The run with --view and, attached once its control.json is there, `view --run`."""
    base = tmp_path_factory.mktemp("view")
    out, procs = base / "run", Procs()
    run_log, view_log = base / "run.log", base / "view.log"
    try:
        with open(run_log, "w") as f:
            run = procs.start(
                "-m", "orchestrator.cli", "run", *RUN, "--view", "--out", str(out), stderr=f, stdout=f
            )
        deadline = time.monotonic() + START_S
        url = _url_of(run_log, run, deadline)
        while not (out / "control.json").exists():
            assert time.monotonic() < deadline and run.poll() is None, run_log.read_text()[-2000:]
            time.sleep(0.1)
        with open(view_log, "w") as f:
            attached = procs.start("-m", "orchestrator.cli", "view", "--run", str(out), stderr=f, stdout=f)
        yield {"base": base, "out": out, "run": run, "url": url, "attached": attached, "view_log": view_log}
    finally:
        procs.stop_all()


def test_the_page_shows_the_merge_with_its_evidence_and_draws_the_merged_map(live):
    url = live["url"]
    with browsing(lambda u: u.startswith(url), offline=False, viewport=(1360, 1000)) as b:
        page, errors = b.page, []
        page.on("pageerror", lambda e: errors.append(str(e)))
        page.goto(url)
        page.wait_for_function(
            "document.querySelectorAll('#timeline li[data-kind=committed]').length > 0",
            timeout=MERGE_S * 1000,
        )
        _show_frame(page, "cluster:r1", min_px=100, timeout_s=30)
        page.click("#timeline li[data-kind=committed]")
        details = page.inner_text("#details")
        assert "merge committed: r1 + r2" in details and "error_m" in details and "edge " in details
        rows = page.eval_on_selector_all("#robots tbody tr", "rows => rows.map(r => r.dataset.robot)")
        assert rows == ["r1", "r2"]
        options = page.eval_on_selector_all("#frame option", "os => os.map(o => o.value)")
        assert options == ["world", "robot:r1", "robot:r2", "cluster:r1"]
        time.sleep(3.0)  # the page goes on updating: its rate is read from its own clock
        updates = page.evaluate("window.viewUpdates")
        page.screenshot(path=str(live["base"] / "view.png"))
        assert len(updates) >= 3 and updates == sorted(updates)
        window_ms = [u for u in updates if u >= updates[-1] - 3000]
        rate = (len(window_ms) - 1) / ((window_ms[-1] - window_ms[0]) / 1000)
        measured = {"updates_per_s": rate, "updates": len(updates)}
        (live["base"] / "page.json").write_text(json.dumps(measured))
        print(f"\nthe page's update rate: {rate:.2f} per s over its last 3 s; {live['base'] / 'view.png'}")
    assert errors == [] and b.requests == [] and b.left_behind == set()


def test_view_run_beside_the_fleet_serves_its_state_and_maps(live):
    url = _url_of(live["view_log"], live["attached"], time.monotonic() + START_S)
    assert url != live["url"]
    deadline = time.monotonic() + MERGE_S
    while True:
        state = json.loads(_get(url + "state.json")[1])
        heard = [r["id"] for r in state["robots"] if r["estimate"] is not None and r["map_version"] > 0]
        if heard == ["r1", "r2"]:
            break
        assert time.monotonic() < deadline, state
        time.sleep(0.5)
    status, png = _get(url + "map/r2.png")
    assert status == 200 and png[:8] == b"\x89PNG\r\n\x1a\n"
    assert json.loads(_get(url + "world.json")[1])["name"] == "area1"  # from the run folder's params.toml


def test_the_run_ends_as_without_the_view_and_takes_its_server_along(live):
    run, attached = live["run"], live["attached"]
    assert run.wait(timeout=300) == EXIT_NOT_COMPLETED
    rep = json.loads((live["out"] / "report.json").read_text())
    assert rep["stop_reason"] == "sim time limit 70 s" and rep["orchestrator"]["cpu_s"] > 0
    assert rep["merges"]["false_merges"] == 0
    with pytest.raises(urllib.error.URLError):
        _get(live["url"] + "state.json", timeout=2)
    assert attached.wait(timeout=60) == 0
    assert "the fleet of run" in live["view_log"].read_text()


def test_replay_view_shows_the_log_s_robots_and_their_maps_without_a_floor_plan(tmp_path):
    """`clusterslam replay LOG --view`: the page of a replayed log, with no world behind it."""
    log, out, procs = tmp_path / "sim.log", tmp_path / "run", Procs()
    record_log(log, 300)
    replay_log = tmp_path / "replay.log"
    try:
        with open(replay_log, "w") as f:
            replay = procs.start(
                "-m", "orchestrator.cli", "replay", str(log), "--poses-are-reference", "--robots", "2",
                "--lockstep", "--lockstep-max-speed", "2", "--view", "--out", str(out), stderr=f, stdout=f,
            )  # fmt: skip
            url = _url_of(replay_log, replay, time.monotonic() + START_S)
        assert json.loads(_get(url + "world.json")[1])["walls"] is None  # a log has no floor plan
        with browsing(lambda u: u.startswith(url), offline=False) as b:
            page, errors = b.page, []
            page.on("pageerror", lambda e: errors.append(str(e)))
            page.goto(url)
            _show_frame(page, "robot:r2", min_px=10, timeout_s=MERGE_S)
            rows = page.eval_on_selector_all("#robots tbody tr", "rows => rows.map(r => r.dataset.robot)")
            assert rows == ["r1", "r2"]
        assert errors == [] and b.requests == [] and b.left_behind == set()
        assert replay.wait(timeout=300) == 0, replay_log.read_text()[-2000:]
        assert json.loads((out / "report.json").read_text())["stop_reason"] == "end of the log"
    finally:
        procs.stop_all()
