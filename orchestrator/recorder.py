"""``--record FILE.mcap``: the run as an MCAP file of ROS 2 messages (profile ``ros2``,
``ros2msg`` schemas, CDR), which Foxglove opens and ``ros2 bag play`` plays.

The observer's zenoh callbacks hand the recorder what they receive (``offer``: a put into a
bounded queue, never a wait; a full queue drops the message and counts it); one writer
thread decodes, builds the messages (``orchestrator.recording``), serializes them
(``rosbags``' CDR) and writes them with the ``mcap`` library. ``close`` drains the queue,
writes the final maps and the MCAP summary, and closes the file. Only a run that records
imports this module.
"""

from __future__ import annotations

import queue
import sys
import threading
from collections import Counter
from typing import BinaryIO

from mcap.writer import CompressionType, Writer

from orchestrator import ros_messages as ros
from orchestrator.params import RecordParams
from orchestrator.recording import Recording, floor_plan_record
from orchestrator.report import map_origin
from protocol import codec
from protocol.messages import LaserScan, MapSnapshot, Odometry
from protocol.schema import ProtocolError

COMPRESSION = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "none": CompressionType.NONE}
RAW_KINDS = {"scan": LaserScan, "odom": Odometry, "map": MapSnapshot}  # handed over as payload bytes
# (a map snapshot with its key's robot: a snapshot that names another is dropped, as the run does)
_CLOSE = ("close", None)


class Recorder:
    """Writes ``file`` (open for binary writing; the recorder closes it). ``start`` once the
    observer is up; ``offer`` may be called before."""

    def __init__(self, file: BinaryIO, params: RecordParams, scan_time_s: float, replay: bool):
        self.file, self.params = file, params
        self.scan_time_s, self.replay = scan_time_s, replay
        self.queue: queue.Queue = queue.Queue(maxsize=params.queue_messages)
        self.lock = threading.Lock()
        self.dropped: Counter = Counter()  # kind -> messages the full queue dropped
        self.bad: Counter = Counter()  # kind -> payloads that did not decode
        self.counts: dict[str, list] = {}  # topic -> [message type, messages written]
        self.error: str | None = None  # the first write that failed: nothing is written after it
        self.writer = Writer(file, chunk_size=params.chunk_bytes, compression=COMPRESSION[params.compression])
        self.writer.start(profile="ros2", library="clusterslam")
        self.schemas: dict[str, int] = {}
        self.channels: dict[str, int] = {}
        self.recording: Recording | None = None
        self.thread = threading.Thread(target=self._write_all, name="recorder", daemon=True)

    def offer(self, kind: str, message) -> None:
        """From a zenoh callback: queue ``message`` for the writer, or drop and count it."""
        try:
            self.queue.put_nowait((kind, message))
        except queue.Full:
            with self.lock:
                self.dropped[kind] += 1

    def start(self, observer, raster=None) -> None:
        """Start writing; a simulated run's truth ``raster`` (``TruthRaster``) goes first."""
        if raster is not None:
            self._write([floor_plan_record(raster.occupied, raster.reachable_free, raster.geometry)])
        self.recording = Recording(
            lambda robot, sim_s: map_origin(observer, robot, sim_s),
            self.scan_time_s,
            self.params.cluster_map_every_s,
            self.replay,
        )
        self.thread.start()

    def close(self, final_maps: dict[str, MapSnapshot]) -> dict:
        """Write what is queued, then ``final_maps`` and the clusters' maps fused from them;
        finish the file. Returns what was recorded (report.json's ``recording``)."""
        if self.thread.is_alive():
            self.queue.put(_CLOSE)
            self.thread.join()
        if self.recording is not None:
            try:
                self._write(self.recording.finish(final_maps))
            except Exception as e:  # as in the writer thread: the run's end goes on
                self._failed(e)
        try:
            self.writer.finish()
        except (OSError, ValueError) as e:
            self._failed(e)
        finally:
            self.file.close()
        with self.lock:
            dropped = dict(self.dropped)
        return {
            "file": getattr(self.file, "name", ""),
            "topics": {
                t: {"type": msgtype, "messages": n} for t, (msgtype, n) in sorted(self.counts.items())
            },
            "messages": sum(n for _, n in self.counts.values()),
            "dropped": dropped,
            "dropped_messages": sum(dropped.values()),
            "bad_payloads": dict(self.bad),
            "error": self.error,
        }

    # ------------------------------------------------------------------------ the writer thread

    def _write_all(self) -> None:
        while (item := self.queue.get()) is not _CLOSE:
            kind, message = item
            key_robot, message = message if kind == "map" else (None, message)
            if kind in RAW_KINDS:
                try:
                    message = codec.decode(message, RAW_KINDS[kind])
                except ProtocolError:
                    self.bad[kind] += 1
                    continue
                if key_robot not in (None, message.robot):
                    self.bad[kind] += 1
                    continue
            try:
                self._write(self.recording.take(kind, message))
            except Exception as e:  # a recording that fails must not stop the run, nor hang its close
                self._failed(e)

    def _write(self, records) -> None:
        for r in records:
            if self.error is not None:
                return
            try:
                self.writer.add_message(
                    channel_id=self._channel(r),
                    log_time=round(r.t_s * 1e9),
                    publish_time=round(r.t_s * 1e9),
                    data=ros.serialize(r.message, r.msgtype),
                )
            except (OSError, ValueError) as e:
                self._failed(e)
                return
            self.counts[r.topic][1] += 1

    def _channel(self, r) -> int:
        if r.topic not in self.channels:
            if r.msgtype not in self.schemas:
                self.schemas[r.msgtype] = self.writer.register_schema(
                    r.msgtype, "ros2msg", ros.msgdef(r.msgtype).encode()
                )
            self.channels[r.topic] = self.writer.register_channel(
                r.topic, "cdr", self.schemas[r.msgtype], {"offered_qos_profiles": ros.offered_qos(r.latched)}
            )
            self.counts[r.topic] = [r.msgtype, 0]
        return self.channels[r.topic]

    def _failed(self, e: Exception) -> None:
        if self.error is None:
            self.error = f"{type(e).__name__}: {e}"
            print(
                f"recorder: {self.file.name}: writing failed ({self.error}); not recording", file=sys.stderr
            )
