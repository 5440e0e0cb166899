"""``clusterslam bench view``: what the live view costs the run it shows.

The same seeded real-time run (``world``, ``robots``, ``speed``, ``sim_s`` of sim time, no
coverage stop) twice per round, without and with ``--view``, the order alternating round by
round (plain, view; view, plain; ...) so that a machine whose load drifts weighs on both. In
the run with the view a page's requests go on all the time (a bounded poller in this
process at the page's rate, ``view.poll_hz``: ``/state.json`` with its cursor, and the map
of ``frame`` whenever its version changes, as the page does; a headless browser would share
the 2 cores with the run). From each run's report.json: the orchestrator's own CPU
(``orchestrator.cpu_s``: every thread, up to the end of the run's processes), its peak
memory, and the agents' scans processed and dropped; from the poller, its answers per
second. Prints the table and writes DIR/table.md and DIR/report.json.
"""

from __future__ import annotations

import json
import re
import subprocess
import sys
import threading
import time
import urllib.error
import urllib.request
from pathlib import Path

from orchestrator.bench.command import Bench
from orchestrator.outputs import write_json
from orchestrator.params import write_bench_params
from orchestrator.processes import run_command
from protocol.flags import Flag

URL_RE = re.compile(r"^view: (http://\S+/)")
HTTP_TIMEOUT_S = 10.0


class Poller:
    """A page's requests to ``url`` at ``hz`` on a thread, until ``stop``: the state (with
    the timeline cursor) and the map of ``frame`` at each new version."""

    def __init__(self, url: str, hz: float, frame: str):
        self.url, self.period_s, self.frame = url, 1.0 / hz, frame
        self.answers = self.images = self.failures = self.bytes = 0
        self.first_s = self.last_s = None
        self.done = threading.Event()
        self.thread = threading.Thread(target=self._poll, name="poller", daemon=True)

    def _get(self, path: str) -> bytes | None:
        try:
            with urllib.request.urlopen(self.url + path, timeout=HTTP_TIMEOUT_S) as r:
                body = r.read()
        except (urllib.error.URLError, OSError):
            self.failures += 1
            return None
        self.bytes += len(body)
        return body

    def _image(self, state: dict) -> str | None:
        """The path of the map the page would show, with its version."""
        robots = state["robots"]
        if self.frame == "world" or not robots:
            return None
        clusters = sorted(state["clusters"], key=lambda c: -len(c["members"]))
        if self.frame == "cluster" and clusters:
            return f"cluster/{clusters[0]['frame']}.png?v={clusters[0]['version']}"
        return f"map/{robots[0]['id']}.png?v={robots[0]['map_version']}" if robots[0]["map_version"] else None

    def _poll(self) -> None:
        since, shown = 0, None
        while not self.done.is_set():
            started = time.monotonic()
            body = self._get(f"state.json?since={since}")
            if body is not None:
                state = json.loads(body)
                since = state["next"]
                self.answers += 1
                self.first_s = self.first_s or started
                self.last_s = time.monotonic()
                image = self._image(state)
                if image is not None and image != shown and self._get(image) is not None:
                    shown, self.images = image, self.images + 1
            self.done.wait(max(0.0, self.period_s - (time.monotonic() - started)))

    def start(self) -> None:
        self.thread.start()

    def stop(self) -> dict:
        self.done.set()
        self.thread.join(timeout=2 * HTTP_TIMEOUT_S)
        span_s = (self.last_s - self.first_s) if self.answers > 1 else None
        return {
            "answers": self.answers,
            "answers_per_s": (self.answers - 1) / span_s if span_s else None,
            "images": self.images,
            "failures": self.failures,
            "bytes": self.bytes,
        }


def _run_argv(params, viewed: bool, out: Path) -> list[str]:
    return run_command(
        "--world", params.world, "--robots", str(params.robots),
        "--speed", f"{params.speed:g}", "--seed", str(params.seed), "--max-sim-time", f"{params.sim_s:g}",
        "--until-coverage", "1", "--out", str(out), "--overwrite", *(["--view"] if viewed else []),
    )  # fmt: skip


def one_run(params, view_params, viewed: bool, out: Path, log=sys.stderr) -> dict:
    """One run to ``out``, with the view and a poller on it if ``viewed``: its figures."""
    run = subprocess.Popen(
        _run_argv(params, viewed, out), stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    lines: list[str] = []
    found = threading.Event()
    poller: list[Poller] = []

    def read_stderr():
        for line in run.stderr:
            lines.append(line)
            m = URL_RE.match(line)
            if m and viewed and not poller:
                poller.append(Poller(m.group(1), view_params.poll_hz, params.frame))
                poller[0].start()
                found.set()

    reader = threading.Thread(target=read_stderr, daemon=True)
    reader.start()
    t0 = time.monotonic()
    try:
        run.wait(timeout=params.run_timeout_s)
    except subprocess.TimeoutExpired:
        run.kill()  # the run this bench started
        run.wait()
    reader.join(timeout=HTTP_TIMEOUT_S)
    page = poller[0].stop() if poller else None
    report = out / "report.json"
    if not report.is_file():
        print(f"bench view: no report in {out} (exit {run.returncode}): {''.join(lines)[-400:]}", file=log)
        return {"viewed": viewed, "exit": run.returncode, "report": None, "page": page}
    rep = json.loads(report.read_text())
    per_robot = rep["per_robot"].values()
    processed = sum(p["scans_processed"] for p in per_robot)
    dropped = sum(p["scans_dropped"] for p in per_robot)
    return {
        "viewed": viewed,
        "exit": run.returncode,
        "wall_s": time.monotonic() - t0,
        "sim_time_s": rep["sim_time_s"],
        "orchestrator_cpu_s": rep["orchestrator"]["cpu_s"],
        "orchestrator_max_rss_mb": rep["orchestrator"]["max_rss_mb"],
        "scans_processed": processed,
        "scans_dropped": dropped,
        "dropped_fraction": dropped / max(1, processed + dropped),
        "worst_dropped_fraction": max((p["dropped_fraction"] or 0.0) for p in per_robot),
        "page": page,
    }


def markdown(runs: list[dict]) -> str:
    lines = [
        "| run | orchestrator CPU (s) | its peak RSS (MB) | agents' scans dropped (of processed + dropped) "
        "| worst agent | page answers per s | map images |",
        "|---|---|---|---|---|---|---|",
    ]
    for i, r in enumerate(runs, 1):
        name = f"{i}: {'--view' if r['viewed'] else 'plain'}"
        if r.get("orchestrator_cpu_s") is None:
            lines.append(f"| {name} | failed (exit {r['exit']}) | | | | | |")
            continue
        page = r["page"] or {}
        rate = "-" if page.get("answers_per_s") is None else f"{page['answers_per_s']:.2f}"
        dropped = f"{r['scans_dropped']} ({100 * r['dropped_fraction']:.2f} %)"
        lines.append(
            f"| {name} | {r['orchestrator_cpu_s']:.2f} | {r['orchestrator_max_rss_mb']:.0f} | {dropped} "
            f"| {100 * r['worst_dropped_fraction']:.2f} % | {rate} | {page.get('images', '-')} |"
        )
    return "\n".join(lines) + "\n"


def summary(runs: list[dict]) -> dict:
    """Per kind (plain, view): the orchestrator's CPU and the agents' dropped scans of each run."""
    out = {}
    for kind, viewed in (("plain", False), ("view", True)):
        done = [r for r in runs if r["viewed"] == viewed and r.get("orchestrator_cpu_s") is not None]
        out[kind] = {
            "orchestrator_cpu_s": [r["orchestrator_cpu_s"] for r in done],
            "scans_dropped": [r["scans_dropped"] for r in done],
            "dropped_fraction": [r["dropped_fraction"] for r in done],
        }
    return out


def main_view(args, fleet, bench) -> int:
    params = bench.view
    out = args.out or Path("runs") / f"bench-view-{time.strftime('%Y%m%d-%H%M%S')}"
    out.mkdir(parents=True, exist_ok=True)
    write_bench_params(out / "params.toml", fleet, bench)
    runs = []
    for k in range(params.rounds):
        for viewed in (False, True) if k % 2 == 0 else (True, False):
            name = f"round{k + 1}-{'view' if viewed else 'plain'}"
            print(
                f"bench view: {name}: {params.world}, {params.robots} robots, {params.sim_s:g} sim s",
                file=sys.stderr,
            )
            runs.append(one_run(params, fleet.view, viewed, out / name) | {"name": name})
    write_json(out / "report.json", {"bench": "view", "runs": runs, "summary": summary(runs)})
    md = markdown(runs)
    (out / "table.md").write_text(md)
    print(md)
    print(f"table.md and report.json in {out}", file=sys.stderr)
    return 0 if all(r.get("orchestrator_cpu_s") is not None for r in runs) else 1


BENCH = Bench(
    name="view",
    summary="what the live view costs the run: orchestrator CPU and dropped scans without and with --view",
    description="The same real-time run without and with --view and a page's requests, interleaved over "
    "rounds: the orchestrator's CPU and peak memory, the agents' dropped scans, the page's answers per "
    "second (DIR/table.md, report.json).",
    flags=(
        Flag("--world", "bench.view.world", "the world of the runs"),
        Flag("--robots", "bench.view.robots", "robots of the runs", metavar="N"),
        Flag("--speed", "bench.view.speed", "real time at X times", metavar="X"),
        Flag("--sim-s", "bench.view.sim_s", "sim seconds of each run", metavar="SEC"),
        Flag("--rounds", "bench.view.rounds", "pairs of runs (plain and --view), interleaved", metavar="N"),
        Flag("--frame", "bench.view.frame", "what the page shows besides the state"),
    ),
    main=main_view,
)
