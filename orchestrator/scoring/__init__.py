"""Metrics, pure functions of arrays: trajectory error and coverage (``trajectory``), the
relation-based error of Kuemmerle et al. 2009 (``relations``), merge scoring against the truth
(``merges``), and two checks of a log's reference against its own scans (``scan_check``:
point-to-line ICP; ``reference_check``: re-matched reference poses).

Entry: ``trajectory.trajectory_errors``, ``relations.relation_errors``,
``merges.score_merges``.
"""
