"""Files a run leaves behind: map images, ROS map_server maps, TUM trajectories, truth.png.

Pillow writes the images (PNG and binary PGM) — a well-kept encoder beats one of our own.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
from PIL import Image, ImageDraw

from protocol.grid import GridGeometry, free_mask, occupied_mask
from protocol.se2 import wrap

# ROS map_server trinary values
PGM_OCCUPIED, PGM_FREE, PGM_UNKNOWN = 0, 254, 205
ROBOT_COLOURS = [
    (220, 40, 40),
    (30, 110, 230),
    (20, 160, 60),
    (230, 140, 0),
    (150, 60, 200),
    (0, 170, 170),
    (200, 0, 120),
    (120, 120, 0),
]


def trinary_image(occupancy: np.ndarray) -> np.ndarray:
    """ROS int8 occupancy [rows, cols] -> uint8 image rows top-down (y up on screen)."""
    img = np.full(occupancy.shape, PGM_UNKNOWN, np.uint8)
    img[free_mask(occupancy)] = PGM_FREE
    img[occupied_mask(occupancy)] = PGM_OCCUPIED
    return np.flipud(img)


def write_ros_map(path_stem: Path, occupancy: np.ndarray, geometry: GridGeometry) -> None:
    """``<stem>.pgm`` + ``<stem>.yaml`` in the ROS map_server format, and ``<stem>.png``."""
    img = Image.fromarray(trinary_image(occupancy), mode="L")
    img.save(path_stem.with_suffix(".pgm"))
    img.save(path_stem.with_suffix(".png"))
    yaml = (
        f"image: {path_stem.with_suffix('.pgm').name}\n"
        f"resolution: {geometry.resolution:.6f}\n"
        f"origin: [{geometry.origin_x:.6f}, {geometry.origin_y:.6f}, 0.0]\n"
        "negate: 0\noccupied_thresh: 0.65\nfree_thresh: 0.196\nmode: trinary\n"
    )
    path_stem.with_suffix(".yaml").write_text(yaml)


def write_tum(path: Path, t_s, poses) -> None:
    """TUM trajectory: ``t x y z qx qy qz qw`` per line (z = 0, rotation about z)."""
    lines = []
    for t, (x, y, th) in zip(t_s, poses, strict=True):
        lines.append(f"{t:.6f} {x:.6f} {y:.6f} 0 0 0 {math.sin(th / 2):.9f} {math.cos(th / 2):.9f}")
    path.write_text("\n".join(lines) + ("\n" if lines else ""))


def read_tum(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """A planar TUM trajectory (``write_tum``'s format; ``#`` comments and blank lines
    allowed): times [n] s and poses [n, 3] (x m, y m, theta rad about z). A line that is not
    8 numbers raises ValueError naming the file and line."""
    times, poses = [], []
    for number, line in enumerate(Path(path).read_text().splitlines(), 1):
        if not line.strip() or line.lstrip().startswith("#"):
            continue
        try:
            t, x, y, _z, _qx, _qy, qz, qw = (float(v) for v in line.split())
        except ValueError:
            raise ValueError(
                f"{path}:{number}: a TUM line is 8 numbers 't x y z qx qy qz qw', got {line.strip()[:60]!r}"
            ) from None
        times.append(t)
        poses.append((x, y, 2.0 * math.atan2(qz, qw)))
    poses = np.array(poses, float).reshape(-1, 3)
    poses[:, 2] = wrap(poses[:, 2])
    return np.array(times, float), poses


def write_truth_png(
    path: Path,
    occupied: np.ndarray,
    reachable_free: np.ndarray,
    geometry: GridGeometry,
    trajectories: dict[str, tuple[np.ndarray, np.ndarray]],
    scale: int = 2,
) -> None:
    """The true floor plan (walls black, reachable free white, elsewhere grey) with each
    robot's true trajectory (solid) and estimated one (thin, lighter), world frame."""
    img = np.full(occupied.shape, 170, np.uint8)
    img[reachable_free] = 255
    img[occupied] = 0
    rgb = Image.fromarray(np.flipud(img), mode="L").convert("RGB")
    rgb = rgb.resize((rgb.width * scale, rgb.height * scale), Image.NEAREST)
    draw = ImageDraw.Draw(rgb)

    def px(xy):
        c = (xy[:, 0] - geometry.origin_x) / geometry.resolution * scale
        r = (geometry.rows - (xy[:, 1] - geometry.origin_y) / geometry.resolution) * scale
        return [(float(a), float(b)) for a, b in zip(c, r, strict=True)]

    for i, (robot, (truth_xy, est_xy)) in enumerate(sorted(trajectories.items())):
        colour = ROBOT_COLOURS[i % len(ROBOT_COLOURS)]
        light = tuple(int(0.45 * c + 0.55 * 255) for c in colour)
        if len(truth_xy) > 1:
            draw.line(px(truth_xy), fill=colour, width=3)
        if len(est_xy) > 1:
            draw.line(px(est_xy), fill=light, width=1)
        if len(truth_xy):
            x, y = px(truth_xy[:1])[0]
            draw.ellipse([x - 5, y - 5, x + 5, y + 5], outline=colour, width=2)
            draw.text((x + 7, y - 7), robot, fill=colour)
    rgb.save(path)


def write_json(path: Path, obj) -> None:
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(json.dumps(obj, indent=2, allow_nan=False, default=_json_default) + "\n")
    tmp.replace(path)


def _json_default(o):
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    raise TypeError(f"{type(o).__name__} is not JSON serializable")
