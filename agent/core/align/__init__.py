"""Map-to-map alignment (thesis chapter 4, after Birk and Carpin): the search for T_a_b
between two robots' maps and the evidence it is judged on. Distance maps, picture distance
and acceptance index, adaptive random walk, rotation hypotheses by FFT correlation.

Entry: ``STRATEGIES[name].propose(...)`` and ``.verify(...)`` ("basic", "clustered",
"global"). Read ``strategies.py`` first, then ``search.py`` (the random walk),
``similarity.py`` (the evidence) and ``global_search.py`` with ``hypotheses.py``.
"""

from agent.core.align.similarity import MergeEvidence
from agent.core.align.strategies import (
    STRATEGIES,
    BasicParams,
    ClusteredParams,
    MeetingPrior,
    MergeDecision,
    MergeStrategy,
    VerdictParams,
)

__all__ = [
    "STRATEGIES",
    "BasicParams",
    "ClusteredParams",
    "MeetingPrior",
    "MergeDecision",
    "MergeEvidence",
    "MergeStrategy",
    "VerdictParams",
]
