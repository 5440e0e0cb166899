"""The world: floor plans, pymunk physics, laser / odometry / peer-detector sensors, the radio
model (who hears whom, per tick) and ground truth; or a replayed CARMEN log in its place.

Entry: ``process.run(args)`` (``clusterslam world``), the zenoh shell around
``world.World.step`` (simulation) or ``replay.LogReplay.step`` (a log). Read ``world.py``
first, then ``sensors.py`` and ``radio.py``; ``floorplan.py`` and ``rosmap.py`` load worlds,
``carmen.py`` reads logs. Only ``physics.py`` imports pymunk.
"""
