"""One robot: ``core`` holds its pure algorithms (no clock, no network, no global RNG) and
``shell`` the zenoh process around them.

Entry: ``agent.shell.node`` (``clusterslam agent``) runs one robot; it calls
``agent.core.robot.agent_tick`` once per laser scan. Read ``agent/core/robot.py`` first, then
the subsystem folders of ``agent/core``.
"""
