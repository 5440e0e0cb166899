"""The live page's map images: an occupancy grid as a PNG whose unknown cells are
transparent (the truth's walls show through), rows top-down, and the geometry the page
places it with (HTTP headers)."""

from __future__ import annotations

import io

import numpy as np
from PIL import Image

from orchestrator.outputs import PGM_UNKNOWN, trinary_image
from protocol.grid import GridGeometry

COMPRESS_LEVEL = 1  # zlib's fastest: the page is on loopback, the CPU is the run's


def map_png(occupancy: np.ndarray) -> bytes:
    """ROS int8 occupancy [rows, cols] -> a grey-and-alpha PNG, the top row the largest y."""
    grey = trinary_image(occupancy)
    alpha = np.where(grey == PGM_UNKNOWN, 0, 255).astype(np.uint8)
    out = io.BytesIO()
    Image.fromarray(np.dstack([grey, alpha])).save(out, "PNG", compress_level=COMPRESS_LEVEL)
    return out.getvalue()


def geometry_headers(g: GridGeometry) -> dict[str, str]:
    """Where the image lies in its frame: the lower-left corner (m), m per pixel, its size."""
    return {
        "X-Origin-X": f"{g.origin_x:.4f}",
        "X-Origin-Y": f"{g.origin_y:.4f}",
        "X-Resolution": f"{g.resolution:.6f}",
        "X-Rows": str(g.rows),
        "X-Cols": str(g.cols),
    }
