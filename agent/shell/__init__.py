"""The robot's zenoh process around the pure core.

Entry: ``node.run(args)`` (``clusterslam agent``). ``node.py`` holds the tick loop: it takes
each laser scan with its tick's peer detections and radio frames, calls
``agent.core.robot.agent_tick``, publishes the velocity command, status and map snapshots,
and answers map and trajectory queries; ``peer_radio.py`` carries robot-to-robot frames
through the receiver's radio gate.
"""
