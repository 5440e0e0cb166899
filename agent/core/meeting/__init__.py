"""The merge protocol between robots that meet (thesis Algorithm 1, Table 4.1): beacons,
data exchange in chunked transfers, partial localization of the peer, the merge search as
a job, propose / verify / commit, and the leaderless cluster state (a CRDT of edges).

Entry: ``coordinator.meeting_step`` once per scan and ``coordinator.meeting_job_done`` for a
job's result; ``jobs.run_merge_job`` runs a job. Read ``coordinator.py`` first, then
``cluster.py`` (cluster state), ``negotiation.py`` (propose / verify / commit) and
``transfer.py`` (chunked delivery); ``params.py`` holds every knob.
"""
