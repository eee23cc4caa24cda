"""The daemon's configuration: one TOML file, every key declared here with its default, its check
and its documentation.

A wrong key or value is one :class:`ConfigError` line naming the file, the key (``section.key``)
and what it accepts, raised before anything starts, never a traceback later. Three layers, each
run by ``skynav config check FILE`` and by ``skynav run`` alike:

1. reading (:func:`read_config_text`): only a regular file of at most 1 MiB is read (a directory,
   a FIFO, ``/dev/zero`` are refused before they are opened), UTF-8, TOML, nesting bounded;
2. this module (:func:`from_dict`): every key against :data:`SCHEMA` (the checkers of
   :mod:`skynav.core.validation`), the ``[model]`` section by
   :class:`~skynav.core.params.NavParams`, then the rules that join keys (sun-altitude limits,
   unit mountings, the camera's device, path sanity), and the typed sections (:class:`Config`);
3. the components' own checks (:func:`skynav.registry.check`): each part builds the settings
   objects it would build at start (the compass, the heading filter, the MAVLink link, the Zenoh
   session), without opening any device.

``skynav config show`` prints the effective configuration, every key with its documentation.
"""

from __future__ import annotations

import ipaddress
import math
import os
import tomllib
from collections.abc import Callable, Mapping
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any

from .config_sections import (
    AttitudeSection,
    CameraSection,
    MapSection,
    PublisherSection,
    SimulationSection,
    SiteSection,
    SkylightSection,
    SkylightUnit,
    VehicleSection,
)
from .core.errors import ParameterError, short_repr
from .core.params import FIELD_SPECS, NavParams
from .core.validation import Choice, Flag, Int, Real, Text
from .outputs import ros2_graph, zenoh_session
from .publisher import FINE_WAITS
from .safe_files import existing_kind_problem, read_small_file, regular_file_problem

DEFAULT_PATH = Path("/etc/skynav/skynav.toml")
# A unit looking up at least this steeply is a zenith unit (as skynav.sky_pipeline.mount_vectors)
ZENITH_MIN_ELEVATION_DEG = 89.999


class ConfigError(ValueError):
    """A configuration error; the message is one line naming the file, the key and what it
    accepts."""


# ------------------------------------------------------------------------------ reading the file


def read_config_text(path: str | Path) -> str:
    """The text of a configuration file; raises ConfigError with one line naming the file."""
    p = Path(path)
    try:
        data = read_small_file(p)
    except OSError as exc:
        why = exc.strerror or str(exc)
        if why == "no such file":
            why = "no such configuration file"
        raise ConfigError(f"{p}: {why}") from None
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise ConfigError(
            f"{p}: not UTF-8 text (byte 0x{data[exc.start]:02x} at offset {exc.start})"
        ) from None


def parse_toml(text: str, source: str) -> dict[str, Any]:
    """Parse TOML text; raises ConfigError with one line."""
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{source}: not valid TOML: {_one_line(str(exc))}") from None
    except RecursionError:  # tomllib parses nested arrays and inline tables recursively
        raise ConfigError(f"{source}: not valid TOML: nested too deeply") from None
    except ValueError as exc:  # an integer of more digits than Python converts
        raise ConfigError(f"{source}: not valid TOML: {_one_line(str(exc))}") from None


def _one_line(text: str) -> str:
    return " ".join(text.split())


# ------------------------------------------------------------------------------ per-key checks

# A check is a checker of skynav.core.validation (which also normalises the value: 50 -> 50.0 for
# a number) or a function returning None when the value is fine, else what is accepted.
Check = Real | Int | Choice | Flag | Text | Callable[[Any], str | None]


def _real(lo: float = -math.inf, hi: float = math.inf, **kw: Any) -> Real:
    return Real(lo, hi, **kw)


_PATH_TEXT = Text(1, 4096)


def _absolute_path_problem(v: Any, what: str) -> str | None:
    accepted = f"an absolute path to {what}"
    if not isinstance(v, str) or not v:
        return accepted
    if _PATH_TEXT.problem(v) is not None:
        return accepted + " (at most 4096 characters, no control characters)"
    if not os.path.isabs(v):
        return accepted + " (a relative path would depend on the directory skynav starts in)"
    return None


def _vehicle_name(v: Any) -> str | None:
    from .outputs.payloads import PayloadError, check_vehicle

    try:
        check_vehicle(v)
    except PayloadError:
        return ("1 to 64 characters of A-Z a-z 0-9 _ . -, starting with a letter or digit (it "
                "is a Zenoh key segment and the map's owner)")
    return None


def _state_dir(v: Any) -> str | None:
    problem = _absolute_path_problem(v, "a directory")
    if problem is None:
        problem = existing_kind_problem(v, want_dir=True)
        if problem is not None:
            problem = f"an absolute path to a directory ({problem})"
    return problem


def _opt_dir(v: Any) -> str | None:
    if v == "":
        return None
    problem = _state_dir(v)
    return None if problem is None else problem + ' ("" for the default)'


def _map_path(v: Any) -> str | None:
    accepted = "a file name or path (relative to vehicle.state_dir)"
    if _PATH_TEXT.problem(v) is not None or v.endswith("/"):
        return accepted + ", no control characters, not ending in /"
    if Path(v).name in ("", ".", ".."):
        return accepted + " that names a file"
    return None


def _device_path(v: Any) -> str | None:
    return _absolute_path_problem(v, "a device (e.g. /dev/skylight)")


def _opt_str(v: Any) -> str | None:
    return Text(0, 4096, 'a string ("" for none)').problem(v)


def _mavlink_url(v: Any) -> str | None:
    accepted = "udpin:HOST:PORT | udpout:HOST:PORT | serial:DEVICE:BAUD"
    if Text(1, 512).problem(v) is not None or v.split(":", 1)[0] not in (
            "udpin", "udpout", "serial"):
        return accepted
    return None  # the rest is the link's own parser (the [mavlink] component check)


def _mavlink_key(v: Any) -> str | None:
    if v == "":
        return None
    problem = _absolute_path_problem(v, "a key file")
    if problem is not None:
        return problem + ' ("" for unsigned)'
    problem = regular_file_problem(v, 4096)
    if problem is not None:
        return f'a readable file with the 32-byte MAVLink 2 signing key ({problem}; "" for ' \
               "unsigned)"
    return None  # its content: the [mavlink] component check reads it as the link would


def _zenoh_endpoints(role: str) -> Check:
    def check(v: Any) -> str | None:
        problem = zenoh_session.endpoints_problem(v, role)
        return None if problem is None else f"a list of <protocol>/<address> endpoints; {problem}"

    return check


def _zenoh_pem(kind: str) -> Check:
    return lambda v: zenoh_session.pem_file_problem(v, kind)


def _zenoh_secret(kind: str) -> Check:
    return lambda v: zenoh_session.secret_file_problem(v, kind)


# [skylight] units: one table per unit; each field's checker, and which are required.
_UNIT_FIELDS: dict[str, Real | Int] = {
    "unit": Int(0, 15),
    "azimuth_deg": _real(-360, 360),
    "elevation_deg": _real(-90, 90),
    "rotation_deg": _real(-360, 360),
    "analyser_rotation_deg": _real(-45, 45),
    "weight": _real(0, 1000),
    "saturation_counts": Int(1, 65535),
}
_UNIT_REQUIRED = ("unit", "azimuth_deg", "elevation_deg")
_UNIT_OFFSET = _real(-1e6, 1e6)
_UNIT_GAIN = _real(1e-6, 1e6)
UNITS_ACCEPTED = (
    "a non-empty list of tables {unit = 0..15, azimuth_deg, elevation_deg (-90..90; >= "
    f"{ZENITH_MIN_ELEVATION_DEG:g} is a zenith unit), optional rotation_deg (a zenith unit's "
    "analyser axis), analyser_rotation_deg (-45..45: a ring unit's fitted analyser rotation), "
    "weight >= 0, offsets = [4 counts], gains = [4 factors > 0] in the analyser order I0, I45, "
    "I90, I135, saturation_counts (1..65535: a raw channel at or above it is flagged saturated)}"
)


def units_problem(v: Any) -> str | None:
    """Why ``v`` is not a list of unit mountings, or None; the first problem names the unit."""
    if not isinstance(v, list) or not v:
        return UNITS_ACCEPTED
    seen: set[int] = set()
    for i, u in enumerate(v):
        where = f"units[{i}]"
        if not isinstance(u, dict):
            return f"{UNITS_ACCEPTED}; {where} is not a table"
        unknown = sorted(set(u) - set(_UNIT_FIELDS) - {"offsets", "gains"})
        if unknown:
            return f"{UNITS_ACCEPTED}; {where} has unknown field {short_repr(unknown[0])}"
        for name in _UNIT_REQUIRED:
            if name not in u:
                return f"{UNITS_ACCEPTED}; {where} has no {name}"
        for name, spec in _UNIT_FIELDS.items():
            if name in u and spec.problem(u[name]) is not None:
                return f"{where}.{name} = {short_repr(u[name])}: {spec.accepted}"
        for name, spec in (("offsets", _UNIT_OFFSET), ("gains", _UNIT_GAIN)):
            if name in u:
                vals = u[name]
                if not (isinstance(vals, list) and len(vals) == 4
                        and all(spec.problem(x) is None for x in vals)):
                    return f"{where}.{name} = {short_repr(vals)}: 4 numbers, each " \
                           f"{spec.accepted.removeprefix('a ')}"
        zenith = u["elevation_deg"] >= ZENITH_MIN_ELEVATION_DEG
        if zenith and u.get("analyser_rotation_deg", 0.0) != 0.0:
            return (f"{where}.analyser_rotation_deg: a ring unit's setting; a zenith unit's "
                    "analyser axis is rotation_deg")
        if not zenith and u.get("rotation_deg", 0.0) != 0.0:
            return (f"{where}.rotation_deg: a zenith unit's setting; a ring unit's analyser "
                    "rotation is analyser_rotation_deg")
        if u["unit"] in seen:
            return f"{where}.unit = {u['unit']}: each unit number once (it is there twice)"
        seen.add(u["unit"])
    return None


@dataclass(frozen=True)
class Key:
    """One configuration key: its default, its check and one line of documentation."""

    default: Any
    check: Check
    doc: str

    @property
    def accepts(self) -> str:
        """What a value of this key may be: the checker's phrase (a check function's answer to a
        value of no type at all, which every check refuses with its full description)."""
        if isinstance(self.check, Real | Int | Choice | Flag | Text):
            return self.check.accepted
        return self.check(object()) or ""

    def validate(self, value: Any) -> tuple[Any, str | None]:
        """(the value, normalised, and None) when fine, else (value, what is accepted)."""
        if isinstance(self.check, Real | Int | Choice | Flag | Text):
            problem = self.check.problem(value)
            if problem is None:
                return self.check.check("", value), None
            return value, problem
        return value, self.check(value)


def _ip_address(v: Any) -> str | None:
    accepted = "an IPv4 or IPv6 address, e.g. 127.0.0.1"
    try:
        ipaddress.ip_address(v)
    except (TypeError, ValueError):
        return accepted
    return None


def _ros2_namespace(v: Any) -> str | None:
    accepted = '"" or an absolute ROS name such as /rover1'
    if not isinstance(v, str):
        return accepted
    try:
        ros2_graph.check_namespace(v)
    except ros2_graph.Ros2NameError:
        return accepted
    return None


def _ros2_name(what: str) -> Check:
    def check(v: Any) -> str | None:
        accepted = f"a {what}: letters, digits and _, not starting with a digit"
        return None if isinstance(v, str) and ros2_graph.is_name(v) else accepted

    return check


_LATITUDE = Real(-90, 90, allow_nan=True, nan_means="from GNSS")
_LONGITUDE = Real(-180, 360, allow_nan=True, nan_means="from GNSS")

# section -> key -> Key. `skynav config show` and the README's reference come from this table.
SCHEMA: dict[str, dict[str, Key]] = {
    "vehicle": {
        "name": Key("rover1", _vehicle_name, "vehicle id used in Zenoh keys (skynav/<name>/...)"),
        "state_dir": Key("/var/lib/skynav", _state_dir,
                         "writable directory for the map and numba cache (absolute)"),
    },
    "site": {
        "latitude_deg": Key(float("nan"), _LATITUDE,
                            "fallback latitude when no GNSS fix is available (nan: wait for GNSS)"),
        "longitude_deg": Key(float("nan"), _LONGITUDE,
                             "fallback longitude when no GNSS fix is available (nan: wait for "
                             "GNSS)"),
    },
    "skylight": {
        "source": Key("serial", Choice(("serial", "none")), "where readings come from"),
        "port": Key("/dev/skylight", _device_path,
                    "serial device (see systemd/99-skylight.rules)"),
        "baud": Key(115200, Int(1200, 4_000_000), "serial baud rate"),
        "stall_timeout_s": Key(1.0, _real(0.05, 60), "no valid sentence for this long = stalled"),
        "max_age_s": Key(0.5, _real(0.01, 10), "an older polarization sample is not used"),
        "min_dop": Key(0.05, _real(0, 1, hi_open=True),
                       "units with a lower degree of polarization are ignored"),
        "min_sun_altitude_deg": Key(0.0, _real(-10, 45), "below this the sun is treated as set "
                                    "(below max_sun_altitude_deg)"),
        "max_sun_altitude_deg": Key(85.0, _real(45, 90), "above this the heading is singular"),
        "phi_sigma_deg": Key(0.3, _real(0.01, 10), "angle-of-polarization noise of a unit at DoP "
                             "1 (a unit's noise is this / DoP; docs/e1-skylight.md)"),
        "sigma_floor_deg": Key(0.8, _real(0, 10), "heading standard deviation added to every "
                               "fix's (what the model's errors leave; docs/e1-skylight.md)"),
        "cost_min_sun_altitude_deg": Key(2.0, _real(-10, 45), "below this sun altitude the fit's "
                                         "cost does not decide the ambiguity (twilight)"),
        "units": Key(
            [{"unit": 0, "azimuth_deg": 0.0, "elevation_deg": 90.0}],
            units_problem,
            "mounting of each unit in the body frame (FRD); elevation 90 = zenith",
        ),
    },
    "camera": {
        "source": Key(
            "depthai",
            Choice(("depthai", "opencv", "recorded", "simulated", "none")),
            "camera driver (simulated: only under skynav run --simulate)",
        ),
        "device": Key("", _opt_str, "opencv: device index or path (e.g. 0, /dev/video0); "
                      "recorded: absolute path of a folder of images or a video"),
        "width": Key(640, Int(16, 4096), "capture width (px)"),
        "height": Key(400, Int(16, 4096), "capture height (px)"),
        "fps": Key(10.0, _real(0.5, 120), "frame rate the core steps at (Hz)"),
    },
    "attitude": {
        "source": Key(
            "autopilot",
            Choice(("autopilot", "imu", "none")),
            "roll/pitch/yaw-rate source for tilt compensation and propagation",
        ),
        "i2c_bus": Key(1, Int(0, 32), "I2C bus number for source = imu"),
        "i2c_address": Key(0x68, Int(0x08, 0x77), "IMU I2C address"),
    },
    "mavlink": {
        "enabled": Key(True, Flag(), "talk to an autopilot"),
        "url": Key("udpout:127.0.0.1:14550", _mavlink_url,
                   "udpin:HOST:PORT | udpout:HOST:PORT | serial:DEVICE:BAUD"),
        "profile": Key("px4", Choice(("px4", "ardupilot")), "ODOMETRY frame conventions"),
        "message": Key(
            "odometry",
            Choice(("odometry", "vision_position_estimate")),
            "which message carries the heading",
        ),
        "system_id": Key(1, Int(1, 255), "the autopilot's system id"),
        "signing_key": Key("", _mavlink_key,
                           'absolute path of the MAVLink 2 signing key file ("": unsigned)'),
        "allow_unsigned": Key(False, Flag(), "with signing_key set, also accept unsigned packets "
                              "(only while the autopilot does not sign yet)"),
        "link_timeout_s": Key(3.0, _real(0.5, 60),
                              "no accepted autopilot message for this long = link lost"),
        "time_base": Key("local", Choice(("local", "autopilot")),
                         "clock of time_usec: ours (both autopilots map it) or, ardupilot only, "
                         "the autopilot's from TIMESYNC (nothing fusable before it converges)"),
        "heading_jump": Key("auto", Choice(("auto", "reset", "slew")),
                            "a heading jump: reset (PX4 resets its yaw), slew (ArduPilot gates "
                            "jumps), auto = by profile"),
        "slew_rate_deg_s": Key(10.0, _real(0.5, 360), "how fast a slewed heading turns (deg/s)"),
        "ardupilot_angle_error": Key("cbrt", Choice(("cbrt", "sqrt")),
                                     "ArduPilot's angle-error formula: cbrt (<= 4.6, safe "
                                     "default) or sqrt (newer); docs/autopilot.md"),
        "attitude_rate_hz": Key(20.0, _real(0, 200), "ATTITUDE rate requested from the autopilot "
                                "(MAV_CMD_SET_MESSAGE_INTERVAL; 0 = do not ask)"),
        "gnss_rate_hz": Key(5.0, _real(0, 50), "GPS_RAW_INT and GLOBAL_POSITION_INT rate "
                            "requested (0 = do not ask)"),
    },
    "zenoh": {
        "enabled": Key(True, Flag(), "publish over Zenoh"),
        "mode": Key("peer", Choice(("peer", "client")), "peer, or client to a router"),
        "connect": Key([], _zenoh_endpoints("connect"),
                       "endpoints to connect to, e.g. tls/192.0.2.1:7447"),
        "listen": Key(list(zenoh_session.DEFAULT_LISTEN), _zenoh_endpoints("listen"),
                      "endpoints to listen on ([] = none); the default is this machine only"),
        "multicast_scouting": Key(False, Flag(),
                                  "announce and discover peers by UDP multicast on the LAN"),
        "tls_ca": Key("", _zenoh_pem("certificate"),
                      'PEM file: the CA that signs the fleet\'s certificates ("": none)'),
        "tls_cert": Key("", _zenoh_pem("certificate"),
                        'PEM file: this daemon\'s certificate, for tls/ endpoints ("": none)'),
        "tls_key": Key("", _zenoh_pem("private key"),
                       'PEM file: the unencrypted private key of tls_cert ("": none)'),
        "tls_mutual": Key(True, Flag(), "demand a certificate signed by tls_ca from TLS peers"),
        "tls_verify_name": Key(True, Flag(),
                               "check that a router's certificate names the connect host"),
        "user": Key("", _opt_str, 'user name this daemon authenticates with ("": none)'),
        "password_file": Key("", _zenoh_secret("password"),
                             'file with the password of user ("": none)'),
        "dictionary_file": Key("", _zenoh_secret("dictionary"),
                               'file of user:password lines allowed to connect ("": anyone)'),
        "acl": Key([], zenoh_session.acl_problem,
                   "access-control entries (docs/security.md); [] = no access control"),
        "acl_default": Key("deny", Choice(("deny", "allow")),
                           "what applies to messages no acl entry matches"),
        "signing_key": Key("", _zenoh_secret("signing key"),
                           'file with the 32-byte HMAC key that signs every sample ("": unsigned)'),
        "signing_key_id": Key("", zenoh_session.key_id_problem,
                              'the id consumers look the key up by ("": the vehicle name)'),
        "open_timeout_s": Key(5.0, _real(0.1, 120), "bound on opening the Zenoh session (s)"),
        "required": Key(False, Flag(), "a session that cannot be opened at start (a listen port "
                        "taken) stops the daemon (exit 2) instead of running degraded "
                        "(zenoh_down) and retrying"),
    },
    "ros2": {
        "enabled": Key(False, Flag(), "publish as a ROS 2 node over rmw_zenoh, through the "
                       "[zenoh] session (docs/ros2.md)"),
        "domain_id": Key(0, Int(0, 232), "ROS_DOMAIN_ID of the ROS 2 graph to join"),
        "namespace": Key("", _ros2_namespace, 'node namespace, e.g. /rover1 ("": none)'),
        "node_name": Key("skynav", _ros2_name("node name"), "ROS 2 node name"),
        "world_frame": Key("map", _ros2_name("frame id"),
                           "frame of the pose, ENU (REP 105: map, it jumps on relocalization)"),
        "body_frame": Key("base_link", _ros2_name("frame id"), "the vehicle's body frame (FLU)"),
        "publish_tf": Key(True, Flag(), "publish world_frame -> body_frame on /tf (off when "
                          "robot_localization owns the tree)"),
        "distro": Key("jazzy", Choice(("humble", "jazzy", "kilted")),
                      "message definitions and type hashes of this ROS 2 distribution"),
    },
    "record": {
        "path": Key("", _opt_str, 'MCAP file the run is recorded to ("": none; skynav run '
                    "--record FILE.mcap sets it; docs/ros2.md)"),
        "image_rate_hz": Key(1.0, _real(0, 30), "camera images recorded per second (JPEG; 0 = "
                             "none)"),
    },
    "view": {
        "enabled": Key(False, Flag(), "serve the live view to Foxglove (skynav run --view turns "
                       "it on; docs/ros2.md)"),
        "host": Key("127.0.0.1", _ip_address, "address the view's WebSocket server binds (no "
                    "authentication: keep it on the loopback, reach it through SSH)"),
        "port": Key(8765, Int(0, 65535), "the view's WebSocket port (0 = one the OS picks)"),
        "image_rate_hz": Key(2.0, _real(0, 30), "camera images served per second (0 = none)"),
    },
    "publisher": {
        "rate_hz": Key(50.0, _real(1, 400), "fixed output rate (Hz)"),
        "fine_wait": Key("hybrid", Choice(FINE_WAITS),
                         "last 1.5 ms before a tick: sleep (the GIL released) then spin the last "
                         "0.3 ms (hybrid), busy wait holding the GIL, spin on the event loop, or "
                         "none (docs/publisher.md)"),
        "max_propagation_s": Key(
            2.0, _real(0.05, 9.0), "how long the gyro may carry the heading without a sky fix "
            "(below the 10 s a UTC step holds the sun)"
        ),
        "max_yaw_rate_rps": Key(
            5.0, _real(0.5, 30.0), "fastest yaw rate the vehicle can turn (rad/s); a faster "
            "attitude sample distrusts the gyro (docs/publisher.md)"
        ),
        "max_gyro_bias_rps": Key(
            0.15, _real(0.01, 1.0), "largest gyro bias the heading filter estimates and takes "
            "off (rad/s); a larger one distrusts the gyro"
        ),
    },
    "map": {
        "path": Key("map.sqlite", _map_path, "map file (relative to state_dir, or absolute)"),
        "spill_dir": Key("", _opt_dir, "where rows that cannot be written at shutdown (disk "
                         "full) are journaled for the next start (\"\": $RUNTIME_DIRECTORY, else "
                         "the map's folder)"),
        "max_pending_rows": Key(10000, Int(100, 10_000_000),
                                "rows held for retry while the map cannot be written"),
    },
    "simulation": {
        "seed": Key(1, Int(0, 2**31 - 1), "seed of the simulated rover"),
        "speed_factor": Key(1.0, _real(0.1, 100), "simulated time per wall-clock second"),
    },
}


# ------------------------------------------------------------------------------ the configuration


@dataclass(frozen=True)
class Config:
    """The effective configuration: the typed sections (``cfg.skylight.units``...), the validated
    model, and ``cfg["section"]["key"]`` for the plain values (the ``[mavlink]`` and ``[zenoh]``
    sections are typed by their parts: ``MavlinkLinkConfig``, ``ZenohSessionConfig``)."""

    sections: dict[str, dict[str, Any]]
    model: NavParams
    source: str
    vehicle: VehicleSection
    site: SiteSection
    skylight: SkylightSection
    camera: CameraSection
    attitude: AttitudeSection
    publisher: PublisherSection
    map: MapSection
    simulation: SimulationSection

    def __getitem__(self, section: str) -> dict[str, Any]:
        return self.sections[section]


def defaults() -> dict[str, dict[str, Any]]:
    return {s: {k: key.default for k, key in keys.items()} for s, keys in SCHEMA.items()}


def _name(key: object) -> str:
    """A section or key name as it can be printed on one line."""
    return key if isinstance(key, str) and key.isidentifier() else short_repr(key)


def from_dict(data: Mapping[str, Any], source: str = "<dict>") -> Config:
    """Validate ``data`` (parsed TOML); raise ConfigError on the first problem."""
    sections = defaults()
    if not isinstance(data, Mapping):
        raise ConfigError(f"{source}: not a table of sections")
    for section, values in data.items():
        if section == "model":
            if not isinstance(values, dict):
                raise ConfigError(f"{source}: [model] must be a table")
            continue
        if section not in SCHEMA:
            raise ConfigError(
                f"{source}: unknown section [{_name(section)}]; known: "
                + ", ".join(sorted([*SCHEMA, "model"]))
            )
        if not isinstance(values, dict):
            raise ConfigError(f"{source}: [{section}] must be a table")
        for key, value in values.items():
            spec = SCHEMA[section].get(key)
            if spec is None:
                raise ConfigError(
                    f"{source}: unknown key {section}.{_name(key)}; known: "
                    + ", ".join(SCHEMA[section])
                )
            value, problem = spec.validate(value)
            if problem is not None:
                raise ConfigError(
                    f"{source}: {section}.{key} = {short_repr(value)} is invalid; accepted: "
                    f"{problem}"
                )
            sections[section][key] = value
    model = _model(data.get("model", {}), source)
    try:
        typed = _typed_sections(sections)
        _check_template_fits_camera(model, typed["camera"])
        _check_mavlink_time_base(sections["mavlink"])
    except ConfigError as exc:
        raise ConfigError(f"{source}: {exc}") from None
    return Config(sections=sections, model=model, source=source, **typed)


def _check_template_fits_camera(model: NavParams, cam: CameraSection) -> None:
    """The template is the camera image shrunk (area averaging only shrinks), so it must fit in
    the image the camera is asked for (a recording, or the simulator, has its own size)."""
    if cam.source not in ("depthai", "opencv"):
        return
    for key, size, limit in (("template_width", model.template_width, ("width", cam.width)),
                             ("template_height", model.template_height, ("height", cam.height))):
        if size > limit[1]:
            raise _invalid(f"model.{key}", size,
                           f"at most camera.{limit[0]} ({limit[1]} px): the template is the "
                           "camera image shrunk")


def _check_mavlink_time_base(mc: Mapping[str, Any]) -> None:
    """PX4 maps every ODOMETRY time_usec with its own TIMESYNC offset once that has converged
    (``Timesync::sync_stamp``): a stamp already on PX4's clock would be mapped twice."""
    if mc["time_base"] == "autopilot" and mc["profile"] == "px4":
        raise _invalid("mavlink.time_base", "autopilot",
                       '"local" with mavlink.profile = "px4" (PX4 maps time_usec with its own '
                       "TIMESYNC offset; the autopilot base would be mapped twice)")


def _model(values: Mapping[str, Any], source: str) -> NavParams:
    known = {f.name for f in fields(NavParams)}
    for key in values:
        if key not in known:
            raise ConfigError(
                f"{source}: unknown key model.{_name(key)}; known: " + ", ".join(sorted(known))
            )
    try:
        return NavParams(**values)
    except ParameterError as e:
        raise ConfigError(
            f"{source}: model.{e.name} = {short_repr(e.value)} is invalid; accepted: {e.accepted}"
        ) from None


def _invalid(key: str, value: Any, accepted: str) -> ConfigError:
    return ConfigError(f"{key} = {short_repr(value)} is invalid; accepted: {accepted}")


def _typed_sections(s: dict[str, dict[str, Any]]) -> dict[str, Any]:
    """The typed sections, and the rules that join keys (raises ConfigError naming a key)."""
    sky = s["skylight"]
    if sky["min_sun_altitude_deg"] >= sky["max_sun_altitude_deg"]:
        raise _invalid("skylight.min_sun_altitude_deg", sky["min_sun_altitude_deg"],
                       f"a number below skylight.max_sun_altitude_deg "
                       f"({fmt_num(sky['max_sun_altitude_deg'])})")
    units = tuple(_unit(u) for u in sky["units"])
    cam = s["camera"]
    _check_camera_device(cam["source"], cam["device"])
    vehicle = VehicleSection(s["vehicle"]["name"], Path(s["vehicle"]["state_dir"]))
    mc = s["map"]
    map_path = Path(mc["path"])
    if not map_path.is_absolute():
        map_path = vehicle.state_dir / map_path
    problem = existing_kind_problem(str(map_path), want_dir=False) or (
        existing_kind_problem(str(map_path.parent), want_dir=True))
    if problem is not None:
        raise _invalid("map.path", mc["path"], f"a map file path ({map_path}: {problem})")
    pub = s["publisher"]
    return {
        "vehicle": vehicle,
        "site": SiteSection(**s["site"]),
        "skylight": SkylightSection(**{**sky, "units": units}),
        "camera": CameraSection(**cam),
        "attitude": AttitudeSection(**s["attitude"]),
        "publisher": PublisherSection(**pub),
        "map": MapSection(map_path, Path(mc["spill_dir"]) if mc["spill_dir"] else None,
                          mc["max_pending_rows"]),
        "simulation": SimulationSection(**s["simulation"]),
    }


def fmt_num(x: float) -> str:
    return f"{x:g}"


def _unit(u: Mapping[str, Any]) -> SkylightUnit:
    def num(key: str, default: float) -> float:
        return float(u.get(key, default))

    sat = u.get("saturation_counts")
    return SkylightUnit(
        unit=int(u["unit"]),
        azimuth_deg=num("azimuth_deg", 0.0),
        elevation_deg=num("elevation_deg", 0.0),
        rotation_deg=num("rotation_deg", 0.0),
        analyser_rotation_deg=num("analyser_rotation_deg", 0.0),
        weight=num("weight", 1.0),
        offsets=tuple(float(x) for x in u.get("offsets", (0.0,) * 4)),  # type: ignore[arg-type]
        gains=tuple(float(x) for x in u.get("gains", (1.0,) * 4)),  # type: ignore[arg-type]
        saturation_counts=None if sat is None else int(sat),
    )


def _check_camera_device(source: str, device: str) -> None:
    if source == "opencv" and not device:
        raise _invalid("camera.device", device,
                       "with camera.source = 'opencv', a device index or path (e.g. 0, "
                       "/dev/video0)")
    if source == "recorded":
        problem = _absolute_path_problem(device, "a folder of images or a video")
        if problem is None and not os.path.exists(device):
            problem = "an existing folder of images or video file (no such file)"
        if problem is not None:
            raise _invalid("camera.device", device, f"with camera.source = 'recorded', {problem}")


def load(path: str | Path) -> Config:
    """Read and validate a TOML file (reading, per-key checks, the rules joining keys; the
    components' checks are :func:`skynav.registry.check`)."""
    source = str(path)
    return from_dict(parse_toml(read_config_text(path), source), source=source)


# ------------------------------------------------------------------------------ showing


def to_toml(cfg: Config) -> str:
    """The effective configuration as TOML text, every key with its documentation as a comment."""
    out: list[str] = []
    for section, keys in SCHEMA.items():
        out.append(f"[{section}]")
        for key, spec in keys.items():
            out.append(f"# {spec.doc}")
            out.append(f"{key} = {_toml_value(cfg.sections[section][key])}")
        out.append("")
    out.append("[model]")
    for f in fields(NavParams):
        out.append(f"{f.name} = {_toml_value(getattr(cfg.model, f.name))}")
    return "\n".join(out) + "\n"


def reference_markdown() -> str:
    """The configuration reference (docs/configuration.md): one table per section, every key with
    its default, what it accepts and what it does."""
    out: list[str] = []
    for section, keys in SCHEMA.items():
        out += [f"### [{section}]", "", "| key | default | accepted | meaning |",
                "| --- | --- | --- | --- |"]
        for key, spec in keys.items():
            default = _toml_value(spec.default).replace("\n", " ")
            cells = (f"`{key}`", f"`{default}`", spec.accepts, spec.doc)
            out.append("| " + " | ".join(c.replace("|", "\\|") for c in cells) + " |")
        out.append("")
    out += ["### [model]", "",
            "Any field of the navigation model's parameters (`skynav.core.params.NavParams`, "
            "docs/model.md):", "", "| key | default | accepted |", "| --- | --- | --- |"]
    for f in fields(NavParams):
        cells = (f"`{f.name}`", f"`{_toml_value(f.default)}`", FIELD_SPECS[f.name].accepted)
        out.append("| " + " | ".join(c.replace("|", "\\|") for c in cells) + " |")
    return "\n".join(out) + "\n"


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        return "nan" if math.isnan(v) else repr(v)
    if isinstance(v, int):
        return str(v)
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, list):
        if all(isinstance(x, dict) for x in v) and v:
            return (
                "[\n"
                + ",\n".join(
                    "  { " + ", ".join(f"{k} = {_toml_value(x)}" for k, x in d.items()) + " }"
                    for d in v
                )
                + ",\n]"
            )
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{ " + ", ".join(f"{k} = {_toml_value(x)}" for k, x in v.items()) + " }"
    raise TypeError(type(v))
