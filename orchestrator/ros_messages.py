"""Our messages as ROS 2 messages (``rosbags``' typestore of ROS 2 Jazzy: plain dataclasses,
serialized to CDR by the same library). Pure: every function builds a message from ours.

Frames (REP 105, one namespace per robot): ``world`` (the simulator's, or a replay's
reference frame), ``rN/map`` (the robot's SLAM frame), ``rN/odom`` (its odometry frame) and
``rN/base_link`` (the robot, where its laser is); a cluster's frame is ``clusters/rK/map``
(rK the cluster's frame robot) and its members' map frames as the cluster places them
``clusters/rK/rN/map``. Poses are planar: z = 0, rotation about z.
"""

from __future__ import annotations

import functools
import math

import numpy as np
from rosbags.interfaces import Qos, QosDurability, QosHistory, QosLiveliness, QosReliability, QosTime
from rosbags.rosbag2.metadata import dump_qos_v8
from rosbags.typesys import Stores, get_typestore

from protocol import messages as ours
from protocol import se2

TYPESTORE = get_typestore(Stores.ROS2_JAZZY)  # these five types are alike in every ROS 2 distro
T = TYPESTORE.types
LASER_SCAN = "sensor_msgs/msg/LaserScan"
ODOMETRY = "nav_msgs/msg/Odometry"
OCCUPANCY_GRID = "nav_msgs/msg/OccupancyGrid"
POSE_STAMPED = "geometry_msgs/msg/PoseStamped"
TF_MESSAGE = "tf2_msgs/msg/TFMessage"
WORLD_FRAME = "world"
TF_TOPIC = "/tf"
TRUTH_MAP_TOPIC = "/truth/map"
_NEVER = QosTime(2147483647, 4294967295)  # rmw's "infinite" duration


def frame(robot: str, leaf: str) -> str:
    """``rN/map``, ``rN/odom``, ``rN/base_link``."""
    return f"{robot}/{leaf}"


def cluster_frame(frame_robot: str) -> str:
    return f"clusters/{frame_robot}/map"


def cluster_member_frame(frame_robot: str, robot: str) -> str:
    return f"clusters/{frame_robot}/{robot}/map"


def topic(robot: str, leaf: str) -> str:
    """``/rN/scan``, ``/rN/odom``, ``/rN/map``, ``/rN/pose``, ``/rN/truth/pose``."""
    return f"/{robot}/{leaf}"


def cluster_topic(frame_robot: str) -> str:
    return f"/clusters/{frame_robot}/map"


def msgdef(msgtype: str) -> str:
    """The ROS 2 message definition of ``msgtype`` with its dependencies (an MCAP ``ros2msg``
    schema)."""
    return TYPESTORE.generate_msgdef(msgtype, ros_version=2)[0]


def serialize(message, msgtype: str) -> bytes:
    return bytes(TYPESTORE.serialize_cdr(message, msgtype))


@functools.cache
def offered_qos(latched: bool) -> str:
    """The ``offered_qos_profiles`` of a channel (MCAP's ros2 profile): reliable, keep last
    10; transient local when ``latched`` (as a map server offers its map), else volatile."""
    durability = QosDurability.TRANSIENT_LOCAL if latched else QosDurability.VOLATILE
    qos = Qos(
        QosHistory.KEEP_LAST, 10, QosReliability.RELIABLE, durability, _NEVER, _NEVER,
        QosLiveliness.AUTOMATIC, _NEVER, False,
    )  # fmt: skip
    return dump_qos_v8([qos])


def stamp(t_s: float):
    """builtin_interfaces/Time of ``t_s`` (s, >= 0), to the nanosecond."""
    ns = round(t_s * 1e9)
    return T["builtin_interfaces/msg/Time"](sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000)


def header(t_s: float, frame_id: str):
    return T["std_msgs/msg/Header"](stamp=stamp(t_s), frame_id=frame_id)


def quaternion_of_yaw(theta: float):
    """The rotation by ``theta`` rad about z."""
    return T["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=math.sin(theta / 2), w=math.cos(theta / 2))


def pose(T_a_b) -> object:
    """geometry_msgs/Pose of the planar T_a_b (x m, y m, theta rad)."""
    x, y, theta = (float(v) for v in T_a_b)
    return T["geometry_msgs/msg/Pose"](
        position=T["geometry_msgs/msg/Point"](x=x, y=y, z=0.0), orientation=quaternion_of_yaw(theta)
    )


def pose_stamped(t_s: float, frame_id: str, T_frame_robot):
    return T[POSE_STAMPED](header=header(t_s, frame_id), pose=pose(T_frame_robot))


def transform(t_s: float, parent: str, child: str, T_parent_child):
    """geometry_msgs/TransformStamped: ``child``'s frame in ``parent``'s."""
    x, y, theta = (float(v) for v in T_parent_child)
    return T["geometry_msgs/msg/TransformStamped"](
        header=header(t_s, parent),
        child_frame_id=child,
        transform=T["geometry_msgs/msg/Transform"](
            translation=T["geometry_msgs/msg/Vector3"](x=x, y=y, z=0.0), rotation=quaternion_of_yaw(theta)
        ),
    )


def tf_message(transforms: list):
    return T[TF_MESSAGE](transforms=transforms)


def laser_scan(scan: ours.LaserScan, t_s: float, scan_time_s: float):
    """sensor_msgs/LaserScan in ``rN/base_link``: the same beams; a beam with no return (ours
    reads range_max) is +inf (REP 117). Our lidar reports from 0 m: range_min 0."""
    ranges = np.asarray(scan.ranges, np.float32).copy()
    ranges[ranges >= scan.range_max] = np.inf
    n = len(ranges)
    return T[LASER_SCAN](
        header=header(t_s, frame(scan.robot, "base_link")),
        angle_min=float(scan.angle_min),
        angle_max=float(scan.angle_min + (n - 1) * scan.angle_increment),
        angle_increment=float(scan.angle_increment),
        time_increment=0.0,
        scan_time=float(scan_time_s),
        range_min=0.0,
        range_max=float(scan.range_max),
        ranges=ranges,
        intensities=np.zeros(0, np.float32),
    )


def odometry(odom: ours.Odometry, t_s: float):
    """nav_msgs/Odometry: the pose in ``rN/odom``, the twist (v, w) in ``rN/base_link``;
    covariances unknown (zero)."""
    v, w = (float(x) for x in odom.twist)
    twist = T["geometry_msgs/msg/Twist"](
        linear=T["geometry_msgs/msg/Vector3"](x=v, y=0.0, z=0.0),
        angular=T["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=w),
    )
    return T[ODOMETRY](
        header=header(t_s, frame(odom.robot, "odom")),
        child_frame_id=frame(odom.robot, "base_link"),
        pose=T["geometry_msgs/msg/PoseWithCovariance"](pose=pose(odom.pose), covariance=np.zeros(36)),
        twist=T["geometry_msgs/msg/TwistWithCovariance"](twist=twist, covariance=np.zeros(36)),
    )


def occupancy_grid(occupancy: np.ndarray, resolution_m: float, origin_xy, t_s: float, frame_id: str):
    """nav_msgs/OccupancyGrid of our int8 grid [rows, cols] (-1 unknown, 0..100): ours and
    ROS's share the layout (row r is y = origin_y + r * resolution, row-major from the
    origin cell), so the cells go as they are."""
    rows, cols = occupancy.shape
    info = T["nav_msgs/msg/MapMetaData"](
        map_load_time=stamp(t_s),
        resolution=float(resolution_m),
        width=cols,
        height=rows,
        origin=pose((origin_xy[0], origin_xy[1], 0.0)),
    )
    data = np.ascontiguousarray(occupancy, np.int8).reshape(-1)
    return T[OCCUPANCY_GRID](header=header(t_s, frame_id), info=info, data=data)


def robot_transforms(status: ours.AgentStatus, t_s: float, T_world_map) -> list:
    """A status's /tf: world -> rN/map (``T_world_map``, from the truth; None: unknown),
    rN/map -> rN/odom (the SLAM's correction of the odometry) and rN/odom -> rN/base_link;
    in a cluster of two or more, its map frame as the cluster places it."""
    r = status.robot
    T_map_odom = se2.compose(np.asarray(status.pose, float), se2.inverse(np.asarray(status.odom_pose, float)))
    out = [] if T_world_map is None else [transform(t_s, WORLD_FRAME, frame(r, "map"), T_world_map)]
    out += [
        transform(t_s, frame(r, "map"), frame(r, "odom"), T_map_odom),
        transform(t_s, frame(r, "odom"), frame(r, "base_link"), status.odom_pose),
    ]
    if status.cluster_frame and len(status.cluster_members) > 1:
        f = status.cluster_frame
        out.append(transform(t_s, cluster_frame(f), cluster_member_frame(f, r), status.T_frame_robot))
    return out


def cluster_placement(frame_robot: str, t_s: float, T_world_frame_map):
    """world -> clusters/rK/map: the cluster's frame is its frame robot's map frame."""
    return transform(t_s, WORLD_FRAME, cluster_frame(frame_robot), T_world_frame_map)
