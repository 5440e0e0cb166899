"""Occupancy-grid SLAM of one robot from a 2D laser and odometry, after Hess et al. 2016
(Cartographer): scan-to-submap tracking, submaps, loop closure by branch and bound, a pose
graph solved by Levenberg-Marquardt, and the map-frame grid rendered from the submaps.

Entry: ``step.slam_step(state, ranges, angles, range_max, odom_pose, params)``. Read
``step.py`` first (its docstring walks through one scan), then ``tracking.py``,
``submaps.py``, ``loop_closure.py`` and ``pose_graph.py``; ``matching/`` holds the scan
matchers, ``optimizer.py`` the sparse solver, ``render.py`` the map painting.
"""
