"""skynav's estimates as the ROS 2 messages a ROS user expects, serialized to CDR by rosbags.

Frames (REP 103, REP 105): ROS positions are ENU (x east, y north, z up) and the body is FLU
(x forward, y left, z up); skynav's are NED and FRD (:mod:`skynav.estimates`). So ``x_enu =
y_ned``, ``y_enu = x_ned``, ``z_enu = -z_ned``, and the ENU yaw is counter-clockwise from east:
``yaw_enu = pi/2 - heading`` (a heading of 90 degrees true, east, is yaw 0). The heading is true
north: no declination enters.

Covariances come from the declared variances (``heading_var_rad2`` on yaw, ``position_var_m2``
on x, y and z); what skynav does not estimate (roll and pitch, which it passes on from the
autopilot; velocities) carries :data:`UNKNOWN_VARIANCE`, so that a filter configured to fuse it
anyway gives it no weight. An invalid heading or position is not sent as a measurement: the
output skips the message (see :class:`~skynav.outputs.ros2_output.Ros2Output`).

The message classes, CDR and RIHS01 type hashes are rosbags' (``rosbags.typesys``), for the
distribution chosen (Jazzy and Kilted have the same definitions and hashes for these types;
Humble's keys carry no hash).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from rosbags.typesys import Stores, get_typestore
from rosbags.typesys.base import Nodetype
from skynav.estimates import Degraded, MapEdge, MapNode, NavEstimate, StatusReport
from skynav.rotations import quaternion_from_euler

ODOMETRY = "nav_msgs/msg/Odometry"
IMU = "sensor_msgs/msg/Imu"
POSE = "geometry_msgs/msg/PoseWithCovarianceStamped"
DIAGNOSTICS = "diagnostic_msgs/msg/DiagnosticArray"
MARKERS = "visualization_msgs/msg/MarkerArray"
TF = "tf2_msgs/msg/TFMessage"
MESSAGE_TYPES = (ODOMETRY, IMU, POSE, DIAGNOSTICS, MARKERS, TF)

# Variance (rad^2 or m^2) of what is not measured: large enough to carry no weight in a filter.
UNKNOWN_VARIANCE = 1e6
DISTRIBUTIONS = {"humble": Stores.ROS2_HUMBLE, "jazzy": Stores.ROS2_JAZZY,
                 "kilted": Stores.ROS2_KILTED}
# Humble has no type hashes: rmw_zenoh's Humble release writes this in their place.
NO_TYPE_HASH = "TypeHashNotSupported"

_NUMPY = {"bool": np.bool_, "byte": np.uint8, "char": np.uint8, "octet": np.uint8,
          "int8": np.int8, "uint8": np.uint8, "int16": np.int16, "uint16": np.uint16,
          "int32": np.int32, "uint32": np.uint32, "int64": np.int64, "uint64": np.uint64,
          "float32": np.float32, "float64": np.float64}


@dataclass(frozen=True, slots=True)
class Frames:
    """Frame ids (REP 105): the world frame of the pose and the vehicle's body frame."""

    world: str = "map"
    body: str = "base_link"


def enu_position(x_ned: float, y_ned: float, z_ned: float) -> tuple[float, float, float]:
    """A local NED position (m) in ENU (m)."""
    return y_ned, x_ned, -z_ned


def enu_yaw(heading_rad: float) -> float:
    """A heading (rad, clockwise from true north) as an ENU yaw (rad, counter-clockwise from
    east), in (-pi, pi]."""
    yaw = math.pi / 2 - heading_rad
    return math.atan2(math.sin(yaw), math.cos(yaw))


def enu_orientation(heading_rad: float, roll_rad: float = 0.0,
                    pitch_rad: float = 0.0) -> tuple[float, float, float, float]:
    """The FLU body's orientation in ENU as a quaternion (x, y, z, w), from the FRD body's Z-Y-X
    Euler angles in NED. Turning both frames (NED -> ENU, FRD -> FLU) keeps the roll, negates the
    pitch and maps the heading to the ENU yaw; NaN roll or pitch (unknown) are taken as 0."""
    roll = 0.0 if math.isnan(roll_rad) else roll_rad
    pitch = 0.0 if math.isnan(pitch_rad) else -pitch_rad
    w, x, y, z = quaternion_from_euler(roll, pitch, enu_yaw(heading_rad))
    return x, y, z, w


class Ros2Messages:
    """Builds and serializes skynav's ROS 2 messages with rosbags' typestore for ``distro``."""

    def __init__(self, distro: str = "jazzy", frames: Frames | None = None,
                 hardware_id: str = "skynav") -> None:
        if distro not in DISTRIBUTIONS:
            raise ValueError(f"distro {distro!r}: one of {', '.join(DISTRIBUTIONS)}")
        self.distro = distro
        self.store = get_typestore(DISTRIBUTIONS[distro])
        self.frames = frames or Frames()
        self.hardware_id = hardware_id

    # ----------------------------------------------------------------------------- typestore

    def type_hash(self, typename: str) -> str:
        """The RIHS01 hash of ``typename`` (REP 2016), as rmw_zenoh puts it in keys (on Humble,
        which has none, :data:`NO_TYPE_HASH`)."""
        if self.distro == "humble":
            return NO_TYPE_HASH
        return self.store.hash_rihs01(typename)

    def serialize(self, message: Any, typename: str) -> bytes:
        """CDR, little endian, with the 4-byte encapsulation header (what rmw_zenoh sends)."""
        return bytes(self.store.serialize_cdr(message, typename))

    def deserialize(self, data: bytes, typename: str) -> Any:
        return self.store.deserialize_cdr(data, typename)

    def msgdef(self, typename: str) -> str:
        """The concatenated ``.msg`` definition (rosbag2's ``ros2msg`` schema text)."""
        text, _ = self.store.generate_msgdef(typename, ros_version=2)
        return text

    def make(self, typename: str, **fields: Any) -> Any:
        """A message of ``typename`` with ``fields`` set and every other field zero, empty or
        recursively so (rosbags' classes want every field)."""
        _consts, defs = self.store.fielddefs[typename]
        values = {}
        for name, (kind, detail) in defs:
            values[name] = fields.pop(name) if name in fields else self._zero(kind, detail)
        if fields:
            raise TypeError(f"{typename} has no field {', '.join(fields)}")
        return self.store.types[typename](**values)

    def _zero(self, kind: Nodetype, detail: Any) -> Any:
        if kind == Nodetype.BASE:
            base = detail[0]
            if base == "string":
                return ""
            if base == "bool":
                return False
            return 0.0 if base.startswith("float") else 0
        if kind == Nodetype.NAME:
            return self.make(detail)
        (inner_kind, inner), length = detail
        if inner_kind == Nodetype.BASE and inner[0] in _NUMPY:
            return np.zeros(length if kind == Nodetype.ARRAY else 0, dtype=_NUMPY[inner[0]])
        if kind == Nodetype.ARRAY:
            return [self._zero(inner_kind, inner) for _ in range(length)]
        return []

    # ------------------------------------------------------------------------------ helpers

    def header(self, stamp_s: float, frame_id: str) -> Any:
        sec = math.floor(stamp_s)
        nanosec = min(int(round((stamp_s - sec) * 1e9)), 999_999_999)
        stamp = self.make("builtin_interfaces/msg/Time", sec=int(sec), nanosec=nanosec)
        return self.make("std_msgs/msg/Header", stamp=stamp, frame_id=frame_id)

    def _quaternion(self, est: NavEstimate) -> Any:
        x, y, z, w = enu_orientation(est.heading_rad, est.roll_rad, est.pitch_rad)
        return self.make("geometry_msgs/msg/Quaternion", x=x, y=y, z=z, w=w)

    def _pose_with_covariance(self, est: NavEstimate) -> Any:
        x, y, z = enu_position(est.x_m, est.y_m, est.z_m)
        pose = self.make("geometry_msgs/msg/Pose",
                         position=self.make("geometry_msgs/msg/Point", x=x, y=y, z=z),
                         orientation=self._quaternion(est))
        cov = np.zeros((6, 6))
        cov[0, 0] = cov[1, 1] = cov[2, 2] = (est.position_var_m2 if est.position_valid
                                             else UNKNOWN_VARIANCE)
        cov[3, 3] = cov[4, 4] = UNKNOWN_VARIANCE  # roll, pitch: not skynav's estimate
        cov[5, 5] = est.heading_var_rad2 if est.heading_valid else UNKNOWN_VARIANCE
        return self.make("geometry_msgs/msg/PoseWithCovariance", pose=pose,
                         covariance=cov.ravel())

    # ----------------------------------------------------------------------------- messages

    def odometry(self, est: NavEstimate, stamp_s: float) -> Any:
        """nav_msgs/Odometry: the pose in the world frame; the twist in the body frame (FLU):
        forward speed and the yaw rate (counter-clockwise positive), unknown variances."""
        vector3 = "geometry_msgs/msg/Vector3"
        twist = self.make(
            "geometry_msgs/msg/Twist",
            linear=self.make(vector3, x=float(est.speed_mps)),
            angular=self.make(vector3, z=-float(est.yaw_rate_rps)),
        )
        twist_cov = np.diag(np.full(6, UNKNOWN_VARIANCE)).ravel()
        return self.make(
            ODOMETRY,
            header=self.header(stamp_s, self.frames.world),
            child_frame_id=self.frames.body,
            pose=self._pose_with_covariance(est),
            twist=self.make("geometry_msgs/msg/TwistWithCovariance", twist=twist,
                            covariance=twist_cov),
        )

    def pose(self, est: NavEstimate, stamp_s: float) -> Any:
        """geometry_msgs/PoseWithCovarianceStamped in the world frame."""
        return self.make(POSE, header=self.header(stamp_s, self.frames.world),
                         pose=self._pose_with_covariance(est))

    def imu(self, est: NavEstimate, stamp_s: float) -> Any:
        """sensor_msgs/Imu carrying only the absolute orientation (true north, ENU) and its
        covariance; angular velocity and acceleration are marked "no estimate" (element 0 of
        their covariance -1, as the message's definition says)."""
        cov = np.diag([UNKNOWN_VARIANCE, UNKNOWN_VARIANCE, est.heading_var_rad2]).ravel()
        none = np.zeros(9)
        none[0] = -1.0
        return self.make(IMU, header=self.header(stamp_s, self.frames.body),
                         orientation=self._quaternion(est), orientation_covariance=cov,
                         angular_velocity_covariance=none,
                         linear_acceleration_covariance=none.copy())

    def tf(self, est: NavEstimate, stamp_s: float) -> Any:
        """tf2_msgs/TFMessage with the world -> body transform."""
        x, y, z = enu_position(est.x_m, est.y_m, est.z_m)
        transform = self.make(
            "geometry_msgs/msg/Transform",
            translation=self.make("geometry_msgs/msg/Vector3", x=x, y=y, z=z),
            rotation=self._quaternion(est),
        )
        stamped = self.make("geometry_msgs/msg/TransformStamped",
                            header=self.header(stamp_s, self.frames.world),
                            child_frame_id=self.frames.body, transform=transform)
        return self.make(TF, transforms=[stamped])

    def diagnostics(self, status: StatusReport, stamp_s: float) -> Any:
        """diagnostic_msgs/DiagnosticArray: one status, OK when nothing is degraded, else WARN
        with the degraded flags; the mode, the flags (names and bits) and every counter as
        values."""
        kv = "diagnostic_msgs/msg/KeyValue"
        values = [self.make(kv, key="mode", value=status.mode),
                  self.make(kv, key="degraded", value=status.degraded.describe()),
                  self.make(kv, key="degraded_bits", value=str(int(status.degraded)))]
        values += [self.make(kv, key=name, value=str(value))
                   for name, value in sorted(status.counters.items())]
        level = 0 if status.degraded == Degraded.NONE else 1
        message = status.mode if level == 0 else f"{status.mode}: {status.degraded.describe()}"
        entry = self.make("diagnostic_msgs/msg/DiagnosticStatus", level=level,
                          name="skynav: navigation", message=message,
                          hardware_id=self.hardware_id, values=values)
        return self.make(DIAGNOSTICS, header=self.header(stamp_s, ""), status=[entry])

    def markers(self, nodes: Sequence[MapNode], edges: Sequence[MapEdge],
                stamp_s: float) -> Any:
        """visualization_msgs/MarkerArray: the map's nodes (a sphere list, id 0) and edges (a
        line list, id 1) in the world frame."""
        point = "geometry_msgs/msg/Point"
        by_id: Mapping[int, MapNode] = {n.node_id: n for n in nodes}

        def enu(node: MapNode) -> Any:
            x, y, z = enu_position(node.x_m, node.y_m, node.z_m)
            return self.make(point, x=x, y=y, z=z)

        identity = self.make("geometry_msgs/msg/Pose",
                             orientation=self.make("geometry_msgs/msg/Quaternion", w=1.0))
        header = self.header(stamp_s, self.frames.world)
        marker = "visualization_msgs/msg/Marker"
        vector3 = "geometry_msgs/msg/Vector3"
        color = "std_msgs/msg/ColorRGBA"
        node_marker = self.make(marker, header=header, ns="skynav_map", id=0, type=7,
                                action=0, pose=identity,
                                scale=self.make(vector3, x=0.4, y=0.4, z=0.4),
                                color=self.make(color, r=0.1, g=0.6, b=1.0, a=1.0),
                                points=[enu(n) for n in nodes])
        edge_points = []
        for edge in edges:
            if edge.src in by_id and edge.dst in by_id:
                edge_points += [enu(by_id[edge.src]), enu(by_id[edge.dst])]
        edge_marker = self.make(marker, header=header, ns="skynav_map", id=1, type=5,
                                action=0, pose=identity,
                                scale=self.make(vector3, x=0.1),
                                color=self.make(color, r=0.9, g=0.9, b=0.9, a=0.8),
                                points=edge_points)
        return self.make(MARKERS, markers=[node_marker, edge_marker])
