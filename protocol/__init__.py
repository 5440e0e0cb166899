"""The contract between processes, pure: key expressions (``keys``), message dataclasses
(``messages`` for world and agents, ``peer`` for robot to robot), the versioned msgpack codec
with strict validation (``codec``, ``schema``), the geometry every process shares (``se2``
transforms, ``grid`` layout and occupancy), zenoh configs (``net``, the one place that
builds them) and command-line value types (``argtypes``).

Entry: ``codec.encode(msg)`` and ``codec.decode(payload, expect=Type)``. Read ``messages.py``
first.
"""
