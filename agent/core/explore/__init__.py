"""Frontier-based exploration of one robot: where to go next and how to get there.

Entry: ``explorer.explore_step(state, logodds, geometry, pose, ...)``, one control tick that
returns the next state and a velocity command. Read ``explorer.py`` first; it picks goals
among the clusters of ``frontiers.py`` by path cost on the inflated planning grid of
``planner.py``, follows the path and recovers when stuck.
"""
