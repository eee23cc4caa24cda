"""MCAP recordings, read back as Foxglove and ``ros2 bag`` read them: with the ``mcap`` library
(profile, schemas, channels, rosbag2's channel metadata) and with rosbags' rosbag2 reader, every
message decoded by rosbags' CDR; each schema's text alone must give the type hash the channel
declares (so a reader with no ROS installed can decode the file)."""

from __future__ import annotations

import asyncio
import csv
import math
from pathlib import Path

import cv2
import pytest
from mcap.reader import make_reader
from rosbags.rosbag2 import Reader as Rosbag2Reader
from rosbags.typesys import Stores, get_types_from_msg, get_typestore
from skynav import cli, config
from skynav.outputs.ros2_messages import Ros2Messages
from skynav.recording import BackgroundRecording, McapRecording
from test_image_replay import _two_session_dataset

JAZZY = get_typestore(Stores.ROS2_JAZZY)


def read_back(path: Path) -> tuple[dict, dict[str, list]]:
    """(channels by topic: (schema name, encoding, metadata)) and the decoded messages by topic,
    with the ``mcap`` library; also checks every schema against its declared hash."""
    channels: dict[str, tuple[str, str, dict]] = {}
    messages: dict[str, list] = {}
    with path.open("rb") as fh:
        reader = make_reader(fh)
        header = reader.get_header()
        assert header.profile == "ros2"
        summary = reader.get_summary()
        for schema in summary.schemas.values():
            assert schema.encoding == "ros2msg"
            # a fresh store knows only what the schema text defines
            store = get_typestore(Stores.EMPTY)
            store.register(_types_of(schema.name, schema.data.decode()))
            hashes = {c.metadata["topic_type_hash"] for c in summary.channels.values()
                      if c.schema_id == schema.id}
            assert hashes == {store.hash_rihs01(schema.name)}, schema.name
        for channel in summary.channels.values():
            schema = summary.schemas[channel.schema_id]
            channels[channel.topic] = (schema.name, channel.message_encoding,
                                       dict(channel.metadata))
        for schema, channel, message in reader.iter_messages():
            assert channel.message_encoding == "cdr"
            messages.setdefault(channel.topic, []).append(
                (message.publish_time, JAZZY.deserialize_cdr(message.data, schema.name)))
    return channels, messages


def _types_of(name: str, text: str) -> dict:
    """The types of a rosbag2 ``ros2msg`` schema: the main type, then ``MSG: pkg/Type``
    sections after lines of ``=``."""
    types: dict = {}
    current, lines = name, []
    for line in text.splitlines():
        if line.startswith("====="):
            types.update(get_types_from_msg("\n".join(lines), current))
            current, lines = "", []
        elif line.startswith("MSG: ") and not current:
            pkg, typ = line[5:].split("/")
            current = f"{pkg}/msg/{typ}"
        else:
            lines.append(line)
    types.update(get_types_from_msg("\n".join(lines), current))
    return types


def test_replay_writes_a_recording_foxglove_and_rosbag2_read(tmp_path: Path, capsys) -> None:
    data, out = tmp_path / "ds", tmp_path / "out"
    _two_session_dataset(data)
    assert cli.main(["replay", str(data), "--out", str(out), "--mcap", "--no-seqslam",
                     "--limit", "30"]) == 0
    assert f"recording: {out / 'replay.mcap'}" in capsys.readouterr().out
    channels, got = read_back(out / "replay.mcap")
    assert channels["/skynav/odom"][0:2] == ("nav_msgs/msg/Odometry", "cdr")
    assert channels["/skynav/map"][0] == "visualization_msgs/msg/MarkerArray"
    assert "durability: 1" in channels["/skynav/map"][2]["offered_qos_profiles"]  # transient
    assert channels["/skynav/ground_truth"][0] == "nav_msgs/msg/Odometry"

    rows = list(csv.DictReader((out / "frames.csv").open(encoding="utf-8")))
    estimated = [r for r in rows if r["est_north_m"] and r["est_east_m"]]
    odom = got["/skynav/odom"]
    assert len(odom) == len(estimated) > 0
    for (stamp_ns, msg), row in zip(odom, estimated, strict=True):
        assert stamp_ns == int(float(row["t_s"]) * 1e9)
        # ENU: x is east, y is north (frames.csv keeps 6 significant digits)
        assert msg.pose.pose.position.x == pytest.approx(float(row["est_east_m"]), rel=1e-5)
        assert msg.pose.pose.position.y == pytest.approx(float(row["est_north_m"]), rel=1e-5)
    valid = [r for r in estimated if r["heading_valid"] == "1"]
    assert len(got.get("/skynav/imu", [])) == len(valid)
    if valid:
        yaw_enu = _yaw(got["/skynav/imu"][0][1].orientation)
        assert yaw_enu == pytest.approx(
            math.atan2(math.cos(math.radians(float(valid[0]["heading_deg"]))),
                       math.sin(math.radians(float(valid[0]["heading_deg"])))), abs=1e-4)
    (markers,) = [m for _, m in got["/skynav/map"]]
    assert len(markers.markers[0].points) > 0

    # rosbags' rosbag2 reader (what `ros2 bag` expects: topics, types, counts) agrees
    with Rosbag2Reader(out / "replay.mcap") as bag:
        counts = {c.topic: c.msgcount for c in bag.connections}
        assert counts["/skynav/odom"] == len(odom)
        assert {c.topic: c.msgtype for c in bag.connections}["/tf"] == "tf2_msgs/msg/TFMessage"
        assert bag.connections[0].ext.offered_qos_profiles  # the QoS parsed back


def _yaw(q) -> float:
    return math.atan2(2 * (q.w * q.z + q.x * q.y), 1 - 2 * (q.y * q.y + q.z * q.z))


def test_replay_mcap_of_a_skylight_replay_is_one_error_line(tmp_path: Path, caplog) -> None:
    assert cli._replay_mcap(tmp_path) == 2
    assert "only image replays" in caplog.text


def test_a_full_background_queue_drops_and_counts(tmp_path: Path) -> None:
    messages = Ros2Messages()
    rec = McapRecording(tmp_path / "x.mcap", messages)
    background = BackgroundRecording(rec, capacity=1)
    import threading

    gate = threading.Event()
    assert background.submit(lambda r: gate.wait(5))  # the writer is busy with this one
    accepted = sum(background.submit(lambda r: None) for _ in range(5))
    gate.set()
    background.close()
    assert accepted + background.dropped == 5 and background.dropped >= 4
    assert rec.closed


def test_record_needs_an_mcap_file_name() -> None:
    with pytest.raises(config.ConfigError, match="MCAP file"):
        cli._with_record(config.from_dict({}), "run.bag")
    cfg = cli._with_record(config.from_dict({}), "run.mcap")
    assert cfg["record"]["path"].endswith("run.mcap") and Path(cfg["record"]["path"]).is_absolute()


@pytest.mark.slow
def test_a_simulated_run_records_estimates_status_map_and_images(tmp_path: Path) -> None:
    from skynav.hil.rig import SimRig
    from skynav.hil.rover_sim import SimConfig
    from skynav.hil.simulate import simulated_config
    from skynav.supervisor import Supervisor

    rig = SimRig(SimConfig(seed=4, laps=1, side_m=20.0), tmp_path / "sim")
    path = tmp_path / "run.mcap"
    cfg = simulated_config(cli._with_record(config.from_dict({}), str(path)), rig,
                           tmp_path / "sim")
    rig.start()
    try:
        asyncio.run(Supervisor(cfg, duration_s=10.0, simulator=rig).run())
    finally:
        rig.stop()
    channels, got = read_back(path)
    print(f"\n[record] {({t: len(v) for t, v in got.items()})}")
    assert len(got["/skynav/odom"]) > 50 and got["/diagnostics"] and got["/skynav/map"]
    images = got["/skynav/camera/compressed"]
    assert 3 <= len(images) <= 15  # about 1 Hz over the run
    import numpy as np

    frame = cv2.imdecode(np.asarray(images[0][1].data), cv2.IMREAD_GRAYSCALE)
    assert frame is not None and frame.ndim == 2 and min(frame.shape) >= 16
    assert frame.std() > 1.0  # the rendered scene, not a blank image
    stamps = [t for t, _ in got["/skynav/odom"]]
    assert stamps == sorted(stamps)
