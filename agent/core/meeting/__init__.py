"""The merge protocol between robots that meet (thesis Algorithm 1, Table 4.1): beacons,
data exchange in chunked transfers, partial localization of the peer, the merge search as
a job, propose / verify / commit, and the leaderless cluster state (a CRDT of edges).

Entry: ``coordinator.meeting_step`` once per scan and ``coordinator.meeting_job_done`` for a
job's result; ``jobs.run_merge_job`` runs a job. Read ``coordinator.py`` first (the step in
order), then its parts: ``contacts.py``, ``exchange.py``, ``agreement.py``, ``sharing.py``;
below them ``cluster.py`` (cluster state), ``negotiation.py`` (propose / verify / commit),
``transfer.py`` (chunked delivery) and ``wire.py``; ``params.py`` holds every knob.
"""
