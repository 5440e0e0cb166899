"""The report pages' charts: real matplotlib PNGs, and matplotlib loaded only where drawn."""

import io
import subprocess
import sys

import numpy as np
from PIL import Image

from orchestrator import plots
from orchestrator.params import ReportParams

PARAMS = ReportParams(chart_width_in=5.0, chart_height_in=2.0, chart_dpi=50)


def _size(png: bytes) -> tuple[int, int]:
    with Image.open(io.BytesIO(png)) as image:
        assert image.format == "PNG"
        image.load()
        return image.size


def _chart_rows(png: bytes) -> np.ndarray:
    """Which pixel rows are not plain white (something is drawn there)."""
    with Image.open(io.BytesIO(png)) as image:
        grey = np.asarray(image.convert("L"))
    return (grey < 250).any(axis=1)


def test_every_chart_is_a_png_of_the_configured_width():
    t = np.linspace(0.0, 60.0, 30)
    pairs = [
        {
            "proposals": {
                "global": {"error_px": 3.0, "accepted": True},
                "basic": {"error_px": 0.0, "accepted": False},
            }
        }
    ]
    charts = [
        plots.coverage_chart(t, np.linspace(0.1, 0.96, 30), [0.9, 0.95], [46.9], PARAMS),
        plots.merge_timeline_chart(
            ["r1", "r2"],
            [{"robot": "r1", "stamp": 46.9, "kind": "committed"}, {"robot": "r9", "stamp": 1.0, "kind": "x"}],
            [{"who": "r2", "t_s": 30.0, "kind": "died"}],
            60.0,
            PARAMS,
        ),
        plots.merge_timeline_chart(["r1"], [], [], 0.0, PARAMS),
        plots.position_error_chart({"r1": (t, np.abs(np.sin(t)))}, PARAMS),
        plots.ours_and_thesis_bars(
            "t", "min", {"area1\nsingle": (1.9, 16.05), "area1\nbasic": (None, 13.56)}, "n/a", PARAMS
        ),
        plots.relation_error_chart("mit-csail", t, np.abs(np.cos(t)) / 10, np.abs(np.sin(t)), PARAMS),
        plots.pair_errors_chart(pairs, ["global", "basic"], 10.0, 40.0, PARAMS),
        plots.speedup_chart({"minpos area2": [(1, 1.0), (2, 1.9), (4, None)], "avoid area2": []}, PARAMS),
    ]
    for png in charts:
        width, height = _size(png)
        assert width == 250 and height >= 60
        assert _chart_rows(png).mean() > 0.5  # axes, labels and data fill the picture


def test_the_thesis_bars_mark_a_missing_value():
    with_value = plots.ours_and_thesis_bars("t", "min", {"a": (10.0, 16.05)}, "n/a", PARAMS)
    without = plots.ours_and_thesis_bars("t", "min", {"a": (None, 16.05)}, "n/a", PARAMS)
    assert with_value != without


def test_the_speedup_chart_leaves_out_a_missing_speedup():
    full = plots.speedup_chart({"s": [(1, 1.0), (2, 1.9), (4, 3.5)]}, PARAMS)
    missing = plots.speedup_chart({"s": [(1, 1.0), (2, 1.9), (4, None)]}, PARAMS)
    assert full != missing and _size(full) == _size(missing)


def test_matplotlib_is_not_imported_until_a_chart_is_drawn():
    """The agents and the world never draw; the orchestrator loads matplotlib at its first chart."""
    modules = "orchestrator.cli, orchestrator.run, orchestrator.report, agent.shell.node, worldsim.process"
    code = f"import sys, {modules}; print('matplotlib' in sys.modules)"
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=120, check=True
    )
    assert out.stdout.strip() == "False"
