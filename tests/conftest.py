"""Hypothesis without its per-example deadline: tests check correctness, not wall time, and
a 200 ms deadline fails property tests on a loaded machine (a property test of the cluster
state failed so while simulated fleets ran beside it)."""

from hypothesis import settings

settings.register_profile("clusterslam", deadline=None)
settings.load_profile("clusterslam")
