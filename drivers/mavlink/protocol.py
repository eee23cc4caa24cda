"""The MAVLink 2 dialect, the ids the link uses, and a header scan that classifies a datagram
without decoding it.

``MAVLINK20=1`` is set before pymavlink is imported: pymavlink chooses its wire protocol and
dialect module once, at import, from that variable, and ODOMETRY (id 331), message extensions and
signing exist only in MAVLink 2. ``setdefault`` keeps an explicit choice made by the environment.
"""

from __future__ import annotations

import os
from typing import NamedTuple

os.environ.setdefault("MAVLINK20", "1")

from pymavlink import mavutil  # noqa: E402  (must follow the MAVLINK20 choice above)

mavlink = mavutil.mavlink

AUTOPILOT_COMPONENT = mavlink.MAV_COMP_ID_AUTOPILOT1
# MAV_COMP_ID_VISUAL_INERTIAL_ODOMETRY: the component id autopilots expect of a source of external
# vision estimates.
DEFAULT_COMPONENT = mavlink.MAV_COMP_ID_VISUAL_INERTIAL_ODOMETRY

MSG_HEARTBEAT = mavlink.MAVLINK_MSG_ID_HEARTBEAT
MSG_SYSTEM_TIME = mavlink.MAVLINK_MSG_ID_SYSTEM_TIME
MSG_GPS_RAW_INT = mavlink.MAVLINK_MSG_ID_GPS_RAW_INT
MSG_ATTITUDE = mavlink.MAVLINK_MSG_ID_ATTITUDE
MSG_GLOBAL_POSITION_INT = mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT
MSG_TIMESYNC = mavlink.MAVLINK_MSG_ID_TIMESYNC
MSG_COMMAND_ACK = mavlink.MAVLINK_MSG_ID_COMMAND_ACK

# The autopilot messages the link decodes; every other message is counted and dropped unparsed.
USED_MESSAGES = frozenset(
    {MSG_HEARTBEAT, MSG_SYSTEM_TIME, MSG_GPS_RAW_INT, MSG_ATTITUDE, MSG_GLOBAL_POSITION_INT,
     MSG_TIMESYNC, MSG_COMMAND_ACK}
)

# Heartbeats of these vehicle types never come from a flight controller.
NON_AUTOPILOT_TYPES = frozenset(
    {
        mavlink.MAV_TYPE_GCS,
        mavlink.MAV_TYPE_ONBOARD_CONTROLLER,
        mavlink.MAV_TYPE_GIMBAL,
        mavlink.MAV_TYPE_ADSB,
        mavlink.MAV_TYPE_CAMERA,
    }
)

_V1, _V2 = mavlink.PROTOCOL_MARKER_V1, mavlink.PROTOCOL_MARKER_V2
_SIGNED = mavlink.MAVLINK_IFLAG_SIGNED
_SIGNATURE_LEN = mavlink.MAVLINK_SIGNATURE_BLOCK_LEN


class PacketHeader(NamedTuple):
    """The routing fields of one packet, read from its header (not checked: no CRC yet), and where
    the packet lies in its datagram (``offset``, ``size`` in bytes)."""

    msgid: int
    system: int
    component: int
    signed: bool
    offset: int = 0
    size: int = 0


def scan_headers(data: bytes) -> list[PacketHeader] | None:
    """Headers of the packets a UDP datagram holds, or None when the datagram is not a sequence of
    whole MAVLink packets (junk, truncation). A few index operations per packet (about 1 us): the
    cheap test that lets the link drop foreign or unneeded traffic before pymavlink checks CRCs
    and unpacks payloads (about 20 us a packet)."""
    out: list[PacketHeader] = []
    make = tuple.__new__  # a NamedTuple's own constructor costs twice as much
    i, n = 0, len(data)
    while i < n:
        magic = data[i]
        if magic == _V2:
            if i + 10 > n:
                return None
            length, incompat = data[i + 1], data[i + 2]
            signed = bool(incompat & _SIGNED)
            size = 12 + length + (_SIGNATURE_LEN if signed else 0)
            if i + size > n:
                return None
            out.append(make(PacketHeader, (data[i + 7] | (data[i + 8] << 8) | (data[i + 9] << 16),
                                           data[i + 5], data[i + 6], signed, i, size)))
        elif magic == _V1:
            if i + 6 > n:
                return None
            size = 8 + data[i + 1]
            if i + size > n:
                return None
            out.append(make(PacketHeader, (data[i + 5], data[i + 3], data[i + 4], False, i, size)))
        else:
            return None
        i += size
    return out
