"""The robot's pure algorithms, one folder per subsystem, composed per scan by ``robot``:

- ``slam/``: occupancy-grid SLAM (tracking, submaps, loop closure, pose graph); ``slam_step``.
- ``explore/``: frontier exploration and path planning; ``explore_step``.
- ``meeting/``: the merge protocol with peers (exchange, peer localization, negotiation,
  transfer, cluster state, radio gate); ``meeting_step``.
- ``align/``: map-to-map alignment search and its evidence (the merge strategies).

Entry: ``robot.agent_tick`` (``robot_step``, SLAM and exploration, plus the meeting): the
whole per-scan step. Read ``robot.py`` first.
"""
