"""`bench merge-pairs`: the key-point rigid fit, the data layout, and a whole run on a small
synthetic data folder with a known transform."""

import argparse
import io
import json
import math
from dataclasses import replace

import numpy as np
import pytest
from PIL import Image, ImageDraw

from orchestrator.bench.merge_pairs import (
    MergePairsParams,
    find_pairs,
    main,
    markdown,
    occupancy_from_png,
    rigid_fit,
    robust_rigid_fit,
    run_merge_pairs,
    transform_error,
    wall_agreement,
    wall_distance_px,
)
from orchestrator.bench.params import BenchParams
from orchestrator.params import FleetParams
from protocol.se2 import compose, inverse, transform_points

RES = 0.025  # m per px, the bench's nominal resolution
# An office floor (m): a corridor, three rooms of different sizes with doors, one alcove.
ROOMS = [(0.5, 0.5, 9.5, 2.5), (0.5, 2.5, 3.5, 6.5), (3.5, 2.5, 8.0, 5.0), (8.0, 2.5, 9.5, 7.5)]
DOORS = [(1.5, 2.5, 2.4, 2.5), (5.0, 2.5, 5.9, 2.5), (8.3, 2.5, 9.2, 2.5)]


def _wall_segments():
    walls = []
    for x0, y0, x1, y1 in ROOMS:
        walls += [(x0, y0, x1, y0), (x1, y0, x1, y1), (x1, y1, x0, y1), (x0, y1, x0, y0)]
    return walls


def _render(T_map_world, size_px, keep=None) -> Image.Image:
    """The floor as seen in a map frame (T_map_world), gray unknown, white free, black walls
    (3 px), doors cut open; ``keep(x, y)`` (world m) limits what the map has seen."""
    image = Image.new("L", size_px, 127)
    draw = ImageDraw.Draw(image)

    def px(points_world):
        xy = transform_points(T_map_world, np.asarray(points_world, float)) / RES - 0.5  # pixel centres
        return [(float(x), float(size_px[1] - 1 - y)) for x, y in xy]  # image rows run downwards

    for x0, y0, x1, y1 in ROOMS:
        draw.polygon(px([(x0, y0), (x1, y0), (x1, y1), (x0, y1)]), fill=255)
    for x0, y0, x1, y1 in _wall_segments():
        draw.line(px([(x0, y0), (x1, y1)]), fill=0, width=3)
    for x0, y0, x1, y1 in DOORS:
        draw.line(px([(x0, y0), (x1, y1)]), fill=255, width=5)
    if keep is not None:
        gray = np.asarray(image).copy()
        rows, cols = np.mgrid[0 : size_px[1], 0 : size_px[0]]
        pts_map = np.column_stack([(cols.ravel() + 0.5) * RES, (size_px[1] - 1 - rows.ravel() + 0.5) * RES])
        world = transform_points(inverse(T_map_world), pts_map)
        gray.reshape(-1)[~keep(world[:, 0], world[:, 1])] = 127
        image = Image.fromarray(gray)
    return image


def _corners_world():
    return np.array(
        sorted(
            {
                (x, y)
                for room in ROOMS
                for x, y in ((room[0], room[1]), (room[2], room[1]), (room[2], room[3]), (room[0], room[3]))
            }
        )
    )


def _keypoints_px(T_map_world, corners_world):
    """Key points (x, y) px, origin lower-left, of world corners in a map frame."""
    return transform_points(T_map_world, corners_world) / RES - 0.5


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory):
    """A data folder in the Halmstad layout: one environment, three sensor maps (b and c in
    turned frames, c seeing only part of the floor), associations a-b plain, a-c pickled
    (object array, as 62 files of the source), b-c stored the other way round (c-b)."""
    root = tmp_path_factory.mktemp("halmstad-like")
    maps = root / "maps" / "ENV" / "pseudo_occupancy"
    notes = root / "annotations"
    maps.mkdir(parents=True)
    notes.mkdir()
    frames = {
        "ENV_01": np.array([0.5, 0.5, 0.0]),
        "ENV_02": np.array([0.5, 9.6, math.radians(-70.0)]),
        "ENV_03": np.array([12.2, 7.5, math.radians(160.0)]),
    }
    keeps = {"ENV_03": lambda x, y: x > 2.8}
    corners = _corners_world()
    for name, T in frames.items():
        _render(T, (500, 500), keeps.get(name)).save(maps / f"{name}.png")
        np.save(notes / f"keypoints_{name}.npy", _keypoints_px(T, corners))
    every = np.column_stack([np.arange(len(corners))] * 2)
    np.save(notes / "association_ENV_01_ENV_02.npy", every)
    np.save(notes / "association_ENV_01_ENV_03.npy", every.astype(object), allow_pickle=True)
    np.save(notes / "association_ENV_03_ENV_02.npy", every[::-1])
    return root, frames


def _true_T(frames, a, b):
    """T_a_b of two map frames, in m (key points sit at pixel centres)."""
    return compose(frames[a], inverse(frames[b]))


def test_rigid_fit_recovers_a_known_transform():
    rng = np.random.default_rng(0)
    points_b = rng.uniform(-20.0, 20.0, (12, 2))
    T_a_b = np.array([3.0, -7.5, math.radians(123.0)])
    points_a = transform_points(T_a_b, points_b)
    np.testing.assert_allclose(rigid_fit(points_b, points_a), T_a_b, atol=1e-9)
    noisy = points_a + rng.normal(0.0, 0.05, points_a.shape)
    fit = rigid_fit(points_b, noisy)
    cost = lambda T: np.sum((transform_points(T, points_b) - noisy) ** 2)  # noqa: E731
    for nudge in np.eye(3) * 1e-3:  # least squares: a minimum
        assert cost(fit) < cost(fit + nudge) and cost(fit) < cost(fit - nudge)
    with pytest.raises(ValueError, match="n >= 2"):
        rigid_fit(points_b[:1], points_a[:1])
    with pytest.raises(ValueError, match="coincident"):
        rigid_fit(np.zeros((3, 2)), np.zeros((3, 2)))


def test_robust_fit_drops_a_wrong_association():
    rng = np.random.default_rng(1)
    points_b = rng.uniform(0.0, 30.0, (20, 2))
    T_a_b = np.array([1.0, 2.0, math.radians(-40.0)])
    points_a = transform_points(T_a_b, points_b) + rng.normal(0.0, 0.1, (20, 2))
    points_a[7] += (25.0, -10.0)  # one key point paired with the wrong one
    params = MergePairsParams()
    fit = robust_rigid_fit(points_b, points_a, params)
    assert fit.dropped == 1 and fit.inliers == 19
    metres, radians = transform_error(fit.T_a_b, T_a_b, fit.centroid_b)
    assert metres < 0.1 and math.degrees(radians) < 0.5
    assert robust_rigid_fit(points_b[:6], transform_points(T_a_b, points_b[:6]), params).dropped == 0


def test_transform_error_is_measured_at_the_pivot():
    T = np.array([1.0, 0.0, 0.0])
    turned = np.array([0.0, 0.0, math.radians(3.0)])
    assert transform_error(T, np.zeros(3), [5.0, 5.0]) == pytest.approx((1.0, 0.0))
    metres, radians = transform_error(turned, np.zeros(3), [0.0, 0.0])
    assert metres == pytest.approx(0.0, abs=1e-12) and radians == pytest.approx(math.radians(3.0))
    assert transform_error(turned, np.zeros(3), [10.0, 0.0])[0] == pytest.approx(
        2 * 10.0 * math.sin(math.radians(1.5))
    )


def test_wall_agreement_is_highest_at_the_true_transform(data_dir):
    root, frames = data_dir
    maps = root / "maps" / "ENV" / "pseudo_occupancy"
    a, _ = occupancy_from_png(maps / "ENV_01.png", RES)
    b, _ = occupancy_from_png(maps / "ENV_02.png", RES)
    walls_a = wall_distance_px(a)
    T_true = _true_T(frames, "ENV_01", "ENV_02")
    right = wall_agreement(a, walls_a, b, T_true, RES, 2.0)
    assert right > 0.95
    for nudge in ([10 * RES, 0.0, 0.0], [0.0, -10 * RES, 0.0], [0.0, 0.0, math.radians(2.0)]):
        assert wall_agreement(a, walls_a, b, compose(np.asarray(nudge), T_true), RES, 2.0) < right - 0.2
    assert math.isnan(wall_agreement(a, walls_a, b, [100.0, 100.0, 0.0], RES, 2.0))  # no overlap


def test_png_convention_flips_rows(tmp_path):
    pixels = np.full((4, 5), 127, np.uint8)
    pixels[0, 1] = 0  # top row of the image: the highest y
    pixels[3, 2] = 255
    Image.fromarray(pixels).save(tmp_path / "m.png")
    occupancy, geometry = occupancy_from_png(tmp_path / "m.png", 0.1)
    assert occupancy.dtype == np.int8 and geometry.shape == (4, 5) and geometry.resolution == 0.1
    assert occupancy[3, 1] == 100 and occupancy[0, 2] == 0 and (occupancy == -1).sum() == 18
    (tmp_path / "bad.png").write_text("not an image")
    with pytest.raises(ValueError, match="bad.png: not a readable map image"):
        occupancy_from_png(tmp_path / "bad.png", 0.1)


def test_pairs_found_in_every_layout_and_fit_exactly(data_dir):
    root, frames = data_dir
    pairs = find_pairs(root, RES)
    assert [(p.name_a, p.name_b) for p in pairs] == [
        ("ENV_01", "ENV_02"),
        ("ENV_01", "ENV_03"),
        ("ENV_02", "ENV_03"),
    ]
    for pair in pairs:
        fit = robust_rigid_fit(pair.keypoints_b, pair.keypoints_a, MergePairsParams())
        np.testing.assert_allclose(
            compose(inverse(_true_T(frames, pair.name_a, pair.name_b)), fit.T_a_b), np.zeros(3), atol=1e-9
        )
        assert fit.dropped == 0 and fit.max_residual_m < 1e-9


def test_bad_layouts_are_clear_errors(tmp_path, data_dir):
    with pytest.raises(ValueError, match="no sensor maps"):
        find_pairs(tmp_path, RES)
    root, _ = data_dir
    broken = tmp_path / "broken"
    (broken / "maps" / "ENV" / "pseudo_occupancy").mkdir(parents=True)
    (broken / "annotations").mkdir()
    for name in ("ENV_01", "ENV_02"):
        (broken / "maps" / "ENV" / "pseudo_occupancy" / f"{name}.png").write_bytes(
            (root / "maps" / "ENV" / "pseudo_occupancy" / f"{name}.png").read_bytes()
        )
        np.save(broken / "annotations" / f"keypoints_{name}.npy", np.zeros((3, 2)))
    np.save(broken / "annotations" / "association_ENV_01_ENV_02.npy", np.array([[0, 0], [1, 5]]))
    with pytest.raises(ValueError, match="association_ENV_01_ENV_02.npy: an index is outside the key points"):
        find_pairs(broken, RES)
    np.save(broken / "annotations" / "association_ENV_01_ENV_02.npy", np.array([[0, 0], [1, 1]]))
    (broken / "annotations" / "association_ENV_01_ENV_02.npy").rename(
        broken / "annotations" / "unrelated.npy"
    )
    with pytest.raises(ValueError, match="no pair of sensor maps has an association file"):
        run_merge_pairs(broken, ["global"], io.StringIO())
    with pytest.raises(ValueError, match="unknown strategies"):
        run_merge_pairs(root, ["nope"], io.StringIO())


def test_a_whole_run_scores_the_strategies(data_dir):
    root, frames = data_dir
    log = io.StringIO()
    report = run_merge_pairs(root, ["global", "clustered"], log)
    assert report["strategies"]["clustered"]["applicable"] is False
    summary = report["strategies"]["global"]
    assert summary["pairs"] == 3 and summary["params"] == "bench"
    assert summary["success_rate"] == pytest.approx(summary["successes"] / 3)
    assert summary["successes"] == 3 and summary["wrong_accepted"] == 0, log.getvalue()
    assert 0.0 < summary["median_time_s"] <= summary["max_time_s"]
    assert 0.0 < summary["median_cpu_s"] <= summary["max_cpu_s"]
    for entry in report["pairs"]:
        truth = _true_T(frames, entry["a"], entry["b"])
        assert entry["truth"]["theta_deg"] == pytest.approx(math.degrees(truth[2]), abs=1e-6)
        row = entry["proposals"]["global"]
        assert row["class"] in {"right", "near", "wrong"} and isinstance(row["accepted"], bool)
        if row["accepted"]:
            assert row["error_px"] <= 10.0 and row["error_deg"] <= 2.0
        assert entry["truth"]["wall_agreement"] > 0.9 and 0.0 <= row["wall_agreement"] <= 1.0
    assert "| global |" in markdown(report) and "not applicable" in markdown(report)
    assert log.getvalue().count("\n") == 3


def test_main_writes_the_report_the_issue_names(data_dir, tmp_path, capsys):
    root, _ = data_dir
    args = argparse.Namespace(out=tmp_path / "out")
    bench = BenchParams()
    pairs = replace(
        bench.merge_pairs,
        data=str(root),
        strategies=("global", "clustered"),
        benchmark=replace(bench.merge_pairs.benchmark, folder=str(tmp_path / "no-bags")),
    )
    assert main(args, FleetParams(), replace(bench, merge_pairs=pairs)) == 0
    captured = capsys.readouterr()
    assert f"(no benchmark bags in {tmp_path / 'no-bags'})" in captured.err
    report = json.loads((tmp_path / "out" / "report.json").read_text())
    assert "benchmark" not in report
    for key in ("success_rate", "wrong_accepted", "median_time_s"):
        assert key in report["strategies"]["global"] and key in report["strategies"]["clustered"]
    assert (tmp_path / "out" / "table.md").read_text() == captured.out


def _copy_layout(root, target, names=("ENV_01", "ENV_02")):
    """A data folder of ``names``' maps and key points from ``root``, without associations."""
    (target / "maps" / "ENV" / "pseudo_occupancy").mkdir(parents=True)
    (target / "annotations").mkdir()
    for name in names:
        for part in (f"maps/ENV/pseudo_occupancy/{name}.png", f"annotations/keypoints_{name}.npy"):
            (target / part).write_bytes((root / part).read_bytes())
    return target


def test_unpaired_key_points_are_dropped_and_counted(data_dir, tmp_path):
    root, frames = data_dir
    target = _copy_layout(root, tmp_path / "unpaired")
    n = len(_corners_world())
    rows = [[np.int64(i), np.int64(i)] for i in range(n)] + [[np.int64(0), None], [None, np.int64(2)]]
    association = np.empty((len(rows), 2), object)
    association[:] = rows
    np.save(target / "annotations" / "association_ENV_01_ENV_02.npy", association, allow_pickle=True)
    (pair,) = find_pairs(target, RES)
    assert pair.unpaired_dropped == 2 and len(pair.keypoints_a) == n
    fit = robust_rigid_fit(pair.keypoints_b, pair.keypoints_a, MergePairsParams())
    np.testing.assert_allclose(compose(inverse(_true_T(frames, "ENV_01", "ENV_02")), fit.T_a_b), 0, atol=1e-9)
    report = run_merge_pairs(target, ["global"], io.StringIO())
    assert report["unpaired_dropped"] == 2 and report["pairs"][0]["unpaired_dropped"] == 2
    assert "2 association rows without a partner (None) dropped, in 1 pairs" in markdown(report)


def test_a_pickle_naming_anything_but_numpy_is_refused(data_dir, tmp_path, capsys):
    root, _ = data_dir
    target = _copy_layout(root, tmp_path / "hostile")
    planted = tmp_path / "planted"
    path = target / "annotations" / "association_ENV_01_ENV_02.npy"
    with open(path, "wb") as f:
        np.lib.format.write_array_header_1_0(f, {"descr": "|O", "fortran_order": False, "shape": (1, 2)})
        f.write(f"cos\nsystem\n(S'touch {planted}'\ntR.".encode())
    with pytest.raises(ValueError, match=r"association_ENV_01_ENV_02\.npy: .*refused to unpickle os\.system"):
        find_pairs(target, RES)
    bench = BenchParams()
    pairs = replace(bench.merge_pairs, data=str(target), strategies=("global",))
    assert main(argparse.Namespace(out=None), FleetParams(), replace(bench, merge_pairs=pairs)) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "association_ENV_01_ENV_02.npy" in err and "os.system" in err
    assert not planted.exists()
