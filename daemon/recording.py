"""MCAP recordings of skynav's ROS 2 messages, as rosbag2 writes them, so that Foxglove opens them
and ``ros2 bag play FILE.mcap`` plays them.

rosbag2's MCAP conventions (``rosbag2_storage_mcap``): the header's profile is ``ros2``; each
type is a schema named ``pkg/msg/Type`` with encoding ``ros2msg`` and the concatenated ``.msg``
definition (the type, then each dependency after a ``====`` line and ``MSG: pkg/Type``); each
topic is a channel with message encoding ``cdr`` and the metadata ``offered_qos_profiles`` (a
YAML list of QoS profiles) and ``topic_type_hash`` (RIHS01, Jazzy and later); each message is
CDR with its encapsulation header, ``log_time`` the time it was recorded and ``publish_time``
its stamp (ns since the Unix epoch). The file is written by the ``mcap`` library; the schemas, CDR
and hashes come from rosbags (:mod:`skynav.outputs.ros2_messages`).

:class:`McapRecording` writes synchronously (a replay); :class:`BackgroundRecording` hands the
writes to a thread with a bounded queue (the daemon's loop never waits on a disk; what does not
fit is dropped and counted).
"""

from __future__ import annotations

import logging
import queue
import threading
from collections.abc import Callable
from pathlib import Path
from typing import Any

from mcap.writer import CompressionType, Writer

from .outputs import ros2_graph as graph
from .outputs.ros2_graph import QosProfile
from .outputs.ros2_messages import Ros2Messages

log = logging.getLogger(__name__)

# rosbag2's offered_qos_profiles, one profile: the numeric rmw enums (the form every rosbag2
# since Humble reads). Durations 0 = unspecified (the default). Written by hand: a fixed template
# of six numbers, not worth a YAML dependency's API.
_QOS_YAML = """- history: {history}
  depth: {depth}
  reliability: {reliability}
  durability: {durability}
  deadline:
    sec: 0
    nsec: 0
  lifespan:
    sec: 0
    nsec: 0
  liveliness: {liveliness}
  liveliness_lease_duration:
    sec: 0
    nsec: 0
  avoid_ros_namespace_conventions: false"""


def qos_yaml(qos: QosProfile) -> str:
    """rosbag2's ``offered_qos_profiles`` text for one publisher of ``qos``."""
    return _QOS_YAML.format(history=qos.history, depth=qos.depth, reliability=qos.reliability,
                            durability=qos.durability, liveliness=graph.LIVELINESS_AUTOMATIC)


class RecordingError(OSError):
    """The recording file cannot be created or written."""


class McapRecording:
    """One MCAP file of ROS 2 messages. Topics are registered on first use."""

    def __init__(self, path: str | Path, messages: Ros2Messages | None = None) -> None:
        self.path = Path(path)
        self.messages = messages or Ros2Messages()
        if self.messages.distro == "humble":  # rosbag2's schemas carry hashes from Jazzy on
            self.messages = Ros2Messages("jazzy", self.messages.frames,
                                         self.messages.hardware_id)
        try:
            self._file = self.path.open("wb")
        except OSError as exc:
            raise RecordingError(f"cannot create the recording {self.path}: {exc}") from exc
        self._writer = Writer(self._file, compression=CompressionType.ZSTD)
        self._writer.start(profile="ros2", library="skynav")
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        self.counts: dict[str, int] = {}
        self.closed = False

    def _channel(self, topic: str, ros_type: str, qos: QosProfile) -> int:
        channel = self._channels.get(topic)
        if channel is not None:
            return channel
        schema = self._schemas.get(ros_type)
        if schema is None:
            schema = self._writer.register_schema(
                name=ros_type, encoding="ros2msg",
                data=self.messages.msgdef(ros_type).encode())
            self._schemas[ros_type] = schema
        channel = self._writer.register_channel(
            topic=topic, message_encoding="cdr", schema_id=schema,
            metadata={"offered_qos_profiles": qos_yaml(qos),
                      "topic_type_hash": self.messages.type_hash(ros_type)})
        self._channels[topic] = channel
        self.counts[topic] = 0
        return channel

    def write(self, topic: str, ros_type: str, message: Any, stamp_ns: int,
              log_time_ns: int | None = None, qos: QosProfile | None = None) -> None:
        """Serialize ``message`` (a rosbags message of ``ros_type``) and append it."""
        self.write_cdr(topic, ros_type, self.messages.serialize(message, ros_type), stamp_ns,
                       log_time_ns, qos)

    def write_cdr(self, topic: str, ros_type: str, payload: bytes, stamp_ns: int,
                  log_time_ns: int | None = None, qos: QosProfile | None = None) -> None:
        channel = self._channel(topic, ros_type, qos or QosProfile())
        try:
            self._writer.add_message(channel, log_time=log_time_ns or stamp_ns, data=payload,
                                     publish_time=stamp_ns, sequence=self.counts[topic] + 1)
        except OSError as exc:
            raise RecordingError(f"cannot write the recording {self.path}: {exc}") from exc
        self.counts[topic] += 1

    def close(self) -> None:
        """Write the summary and close the file (idempotent)."""
        if self.closed:
            return
        self.closed = True
        try:
            self._writer.finish()
        finally:
            self._file.close()


class BackgroundRecording:
    """A :class:`McapRecording` written by its own thread: :meth:`submit` queues a job (a callable
    that writes to the recording, e.g. encodes an image first) and never blocks; a full queue
    drops the job and counts it."""

    def __init__(self, recording: McapRecording, capacity: int = 2048) -> None:
        self.recording = recording
        self._queue: queue.Queue[Callable[[McapRecording], None] | None] = queue.Queue(capacity)
        self.dropped = 0
        self.errors = 0
        self._thread = threading.Thread(target=self._run, name="mcap-writer", daemon=True)
        self._thread.start()

    def submit(self, job: Callable[[McapRecording], None]) -> bool:
        try:
            self._queue.put_nowait(job)
        except queue.Full:
            self.dropped += 1
            return False
        return True

    def _run(self) -> None:
        while True:
            job = self._queue.get()
            if job is None:
                return
            try:
                job(self.recording)
            except Exception as exc:  # noqa: BLE001 - a bad job must not end the recording
                self.errors += 1
                if self.errors == 1:
                    log.warning("recording: a write failed: %s (counting the rest)", exc)

    def close(self, timeout_s: float = 10.0) -> None:
        """Write what is queued (up to ``timeout_s``), then the summary."""
        self._queue.put(None)
        self._thread.join(timeout_s)
        if self._thread.is_alive():
            log.warning("recording: the writer did not finish in %.0f s; %s may lack its "
                        "summary", timeout_s, self.recording.path)
            return
        self.recording.close()
