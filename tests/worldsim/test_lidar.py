"""worldsim.lidar.cast_rays agrees with pymunk's segment_query_first."""

import numpy as np
import pymunk

from worldsim.floorplan import load_world
from worldsim.lidar import cast_rays

RADIUS = 0.25


def _space(walls, circles):
    space = pymunk.Space()
    for x1, y1, x2, y2 in walls:
        space.add(pymunk.Segment(space.static_body, (x1, y1), (x2, y2), 0.0))
    for x, y in circles:
        body = pymunk.Body(body_type=pymunk.Body.STATIC)
        body.position = (x, y)
        space.add(body, pymunk.Circle(body, RADIUS))
    return space


def test_cast_rays_matches_pymunk_on_random_rays_in_area2():
    rng = np.random.default_rng(11)
    walls = load_world("area2").walls
    circles = np.column_stack([rng.uniform(1, 35, 12), rng.uniform(1, 11, 12)])
    space = _space(walls, circles)
    max_range = 10.0
    for _ in range(40):
        pose = (rng.uniform(0.5, 35.5), rng.uniform(0.5, 11.5), rng.uniform(-np.pi, np.pi))
        if np.min(np.hypot(*(circles - pose[:2]).T)) < RADIUS + 0.05:
            continue  # the sensor would be inside a robot
        angles = rng.uniform(-np.pi, np.pi, 30)
        ours = cast_rays(pose, angles, max_range, walls, circles, RADIUS)
        for a, r in zip(angles, ours, strict=True):
            end = (pose[0] + max_range * np.cos(pose[2] + a), pose[1] + max_range * np.sin(pose[2] + a))
            hit = space.segment_query_first(pose[:2], end, 0.0, pymunk.ShapeFilter())
            expected = hit.alpha * max_range if hit is not None else max_range
            assert abs(r - expected) < 1e-9, (pose, a, r, expected)
