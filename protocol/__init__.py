"""The contract between processes, pure: key expressions (``keys``), message dataclasses
(``messages`` for world and agents, ``peer`` for robot to robot), the versioned msgpack codec
with strict validation (``codec``, ``schema``), the geometry every process shares (``se2``,
``grid``), the params checker and files (``params``), the flags that set params (``flags``),
what a run is (``run``) and zenoh configs (``net``, the one place that builds them).

Entry: ``codec.encode(msg)`` and ``codec.decode(payload, expect=Type)``; ``params.Params``
for every params dataclass. Read ``messages.py`` first.
"""
