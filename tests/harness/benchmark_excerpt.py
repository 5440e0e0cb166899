"""Excerpts of the shared SLAM benchmark's bags, written with ``rosbags`` for the tests."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from orchestrator.bench.params import DATASETS

SHARED_BENCHMARK = DATASETS / "slam-benchmark"


def bag_excerpt(name: str, seconds: float, folder: Path, start_s: float = 0.0) -> int:
    """The shared bag's messages from ``start_s`` to ``start_s + seconds`` (s after its
    start; /tf_static's always) and the relations inside them, into ``folder`` as
    ``NAME.orig.bag`` and ``NAME.relations``; returns the relation count."""
    from rosbags.rosbag1 import Reader, Writer

    with (
        Reader(SHARED_BENCHMARK / f"{name}.orig.bag") as reader,
        Writer(folder / f"{name}.orig.bag") as writer,
    ):
        begin_ns = reader.start_time + int(start_s * 1e9)
        end_ns = begin_ns + int(seconds * 1e9)
        connections = {
            c.id: writer.add_connection(c.topic, c.msgtype, msgdef=c.msgdef.data, md5sum=c.digest)
            for c in reader.connections
        }
        scan_stamps = []
        for connection, t_ns, raw in reader.messages(stop=end_ns):
            if t_ns < begin_ns and connection.topic != "/tf_static":
                continue
            writer.write(connections[connection.id], t_ns, raw)
            if connection.topic == "/scan":
                scan_stamps.append(t_ns / 1e9)
    relations = np.loadtxt(SHARED_BENCHMARK / f"{name}.relations", ndmin=2)
    # receipt and header stamps differ a little: keep relations well inside the copied scans
    inside = (relations[:, :2].min(axis=1) > min(scan_stamps) + 1.0) & (
        relations[:, :2].max(axis=1) < max(scan_stamps) - 1.0
    )
    np.savetxt(folder / f"{name}.relations", relations[inside], fmt="%.6f")
    return int(inside.sum())
