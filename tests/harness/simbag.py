"""ROS bags recorded from the simulator, for the bag reader's and the bag replay's tests, written
with ``rosbags`` (ROS 1 ``.bag``, ROS 2 sqlite3 or MCAP).

The robot drives simlog's arc in area1. Scan k (header stamp ``T0 + 0.1 (k + 1)``) is cast
from the laser's true pose with geometry ``GEOMETRIES[k % 4]``: four start angles, 181 or 180
beams, as a real laser may interleave them; a beam without a return reads +inf (REP 117).
Odometry is the true base pose (the odometry frame is the world's), stamped at every scan and
half-way between scans (midpoints linear in x, y and heading): on ``/odom``
(nav_msgs/Odometry) or as ``/tf`` odom -> base_link. ``/tf_static`` mounts the laser at
``T_BASE_LASER`` unless ``mounted`` is False (then the laser is at the base).

``tamper``: {(topic, index): f} edits a message's fields before it is written (``f(fields)``
returns the fields), to plant malformed messages; indices count from 0 per topic.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from protocol.se2 import compose, wrap
from worldsim.floorplan import load_world
from worldsim.lidar import cast_rays
from worldsim.params import WorldParams
from worldsim.world import World

T0 = 1_134_864_629.5  # s
RANGE_MIN_M, RANGE_MAX_M = 0.05, 10.0
T_BASE_LASER = np.array([0.1, 0.0, 0.0])  # the laser 10 cm ahead of the base
GEOMETRIES = (  # (angle_min rad, angle_increment rad, beams)
    (-math.pi / 2, math.pi / 180, 181),
    (-math.pi / 2 + math.pi / 720, math.pi / 180, 180),
    (-math.pi / 2 + math.pi / 360, math.pi / 180, 180),
    (-math.pi / 2 + 3 * math.pi / 720, math.pi / 180, 180),
)


def simulated_run(ticks: int, seed: int = 0, command=(0.35, 0.25)) -> np.ndarray:
    """True base poses [ticks, 3] (world) of simlog's arc, one per 0.1 s tick."""
    world = World(load_world("area1"), ["r1"], WorldParams(), np.random.default_rng(seed))
    return np.array(
        [world.step({"r1": command if k % 80 < 60 else (0.0, 0.6)}).truth.poses[0] for k in range(ticks)]
    )


def scan_times(ticks: int) -> np.ndarray:
    return T0 + 0.1 * np.arange(1, ticks + 1)


def record_bag(
    path: Path,
    ticks: int,
    *,
    ros2: bool = False,
    mcap: bool = False,
    odometry: str = "topic",
    mounted: bool = True,
    tamper: dict | None = None,
) -> np.ndarray:
    """Write the bag (a ROS 2 bag is a directory; with ``mcap`` its storage is one .mcap
    file); returns the true base poses [ticks, 3]."""
    from rosbags.rosbag1 import Writer as Writer1
    from rosbags.rosbag2 import StoragePlugin
    from rosbags.rosbag2 import Writer as Writer2
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    store = get_typestore(Stores.ROS2_HUMBLE if ros2 else Stores.ROS1_NOETIC)
    if not ros2:  # rosbags' ROS 1 store has no tf2_msgs
        store.register(
            get_types_from_msg("geometry_msgs/TransformStamped[] transforms", "tf2_msgs/msg/TFMessage")
        )
    serialize = store.serialize_cdr if ros2 else store.serialize_ros1
    T = store.types
    tamper = tamper or {}
    truth = simulated_run(ticks)
    walls = np.asarray(load_world("area1").walls, float)
    t_scan = scan_times(ticks)

    def header(t_s: float, frame: str):
        stamp = T["builtin_interfaces/msg/Time"](sec=int(t_s), nanosec=int(round((t_s % 1) * 1e9)))
        extra = {} if ros2 else {"seq": 0}
        return T["std_msgs/msg/Header"](stamp=stamp, frame_id=frame, **extra)

    def quaternion(yaw: float):
        return T["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=math.sin(yaw / 2), w=math.cos(yaw / 2))

    def transform(t_s, parent, child, pose):
        vector = T["geometry_msgs/msg/Vector3"](x=float(pose[0]), y=float(pose[1]), z=0.0)
        return T["geometry_msgs/msg/TransformStamped"](
            header=header(t_s, parent),
            child_frame_id=child,
            transform=T["geometry_msgs/msg/Transform"](
                translation=vector, rotation=quaternion(float(pose[2]))
            ),
        )

    messages = []  # (t_ns, topic, type, message)

    def add(topic, msgtype, t_s, fields):
        index = sum(m[1] == topic for m in messages)
        fields = tamper.get((topic, index), lambda f: f)(fields)
        messages.append((int(round(t_s * 1e9)), topic, msgtype, T[msgtype](**fields)))

    T_base_laser = T_BASE_LASER if mounted else np.zeros(3)
    if mounted:
        static = [transform(t_scan[0], "base_link", "laser", T_base_laser)]
        add("/tf_static", "tf2_msgs/msg/TFMessage", t_scan[0], {"transforms": static})
    half = np.column_stack(
        [(truth[:-1, :2] + truth[1:, :2]) / 2, wrap(truth[:-1, 2] + wrap(truth[1:, 2] - truth[:-1, 2]) / 2)]
    )
    odom_t = np.ravel(np.column_stack([t_scan, np.append(t_scan[:-1] + 0.05, np.nan)]))[:-1]
    odom_poses = np.ravel(np.column_stack([truth, np.vstack([half, np.full(3, np.nan)])]))[:-3].reshape(-1, 3)
    for t_s, pose in zip(odom_t, odom_poses, strict=True):
        if odometry == "topic":
            zero = T["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=0.0)
            point = T["geometry_msgs/msg/Point"](x=float(pose[0]), y=float(pose[1]), z=0.0)
            fields = {
                "header": header(t_s, "odom"),
                "child_frame_id": "base_link",
                "pose": T["geometry_msgs/msg/PoseWithCovariance"](
                    pose=T["geometry_msgs/msg/Pose"](position=point, orientation=quaternion(float(pose[2]))),
                    covariance=np.zeros(36),
                ),
                "twist": T["geometry_msgs/msg/TwistWithCovariance"](
                    twist=T["geometry_msgs/msg/Twist"](linear=zero, angular=zero), covariance=np.zeros(36)
                ),
            }
            add("/odom", "nav_msgs/msg/Odometry", t_s, fields)
        else:
            add(
                "/tf",
                "tf2_msgs/msg/TFMessage",
                t_s,
                {"transforms": [transform(t_s, "odom", "base_link", pose)]},
            )
    for k, t_s in enumerate(t_scan):
        angle_min, increment, beams = GEOMETRIES[k % len(GEOMETRIES)]
        angles = angle_min + increment * np.arange(beams)
        ranges = cast_rays(compose(truth[k], T_base_laser), angles, RANGE_MAX_M, walls).astype(np.float32)
        ranges[ranges >= RANGE_MAX_M] = np.inf
        fields = {
            "header": header(t_s, "laser"),
            "angle_min": angle_min,
            "angle_max": float(angles[-1]),
            "angle_increment": increment,
            "time_increment": 0.0,
            "scan_time": 0.1,
            "range_min": RANGE_MIN_M,
            "range_max": RANGE_MAX_M,
            "ranges": ranges,
            "intensities": np.zeros(0, np.float32),
        }
        # received a little after capture: the reader must take the header's stamp
        add("/scan", "sensor_msgs/msg/LaserScan", t_s + 0.02, fields)
    messages.sort(key=lambda m: m[0])
    if ros2:
        plugin = StoragePlugin.MCAP if mcap else StoragePlugin.SQLITE3
        writer = Writer2(path, version=9, storage_plugin=plugin)
    else:
        writer = Writer1(path)
    with writer:
        connections = {}
        for t_ns, topic, msgtype, message in messages:
            if topic not in connections:
                connections[topic] = writer.add_connection(topic, msgtype, typestore=store)
            writer.write(connections[topic], t_ns, serialize(message, msgtype))
    return truth
