"""Zenoh key expressions. Everything of one run lives under ``clusterslam/<run>/`` so that
several runs (or tests) can share a zenoh network without seeing each other."""

from __future__ import annotations

import re

from protocol.schema import robot_id

RUN_RE = re.compile(r"^[A-Za-z0-9_-]{1,64}$")
ROOT = "clusterslam"


class Keys:
    """The key expressions of run ``run``; robot-scoped keys take the robot id."""

    def __init__(self, run: str):
        if not RUN_RE.match(run):
            raise ValueError(f"run id {run!r} must match {RUN_RE.pattern}")
        self.run = run
        self.prefix = f"{ROOT}/{run}"

    def _robot(self, robot: str, leaf: str) -> str:
        return f"{self.prefix}/robot/{robot_id(robot, 'Keys')}/{leaf}"

    # world -> one robot's agent
    def scan(self, robot):
        return self._robot(robot, "scan")

    def odom(self, robot):
        return self._robot(robot, "odom")

    def peers(self, robot):
        return self._robot(robot, "peers")

    def links(self, robot):
        return self._robot(robot, "links")

    # agent -> world
    def cmd(self, robot):
        return self._robot(robot, "cmd")

    # agent -> observers
    def status(self, robot):
        return self._robot(robot, "status")

    def map(self, robot):
        return self._robot(robot, "map")

    def trajectory(self, robot):
        return self._robot(robot, "trajectory")

    def merges(self, robot):
        return self._robot(robot, "merges")

    # robot -> robot, over the radio (the receiver's radio gate drops what it could not hear)
    def peer_to(self, sender, addressee):
        return f"{self.prefix}/peer/{robot_id(sender, 'Keys')}/to/{robot_id(addressee, 'Keys')}"

    def peer_inbox(self, addressee):
        return f"{self.prefix}/peer/*/to/{robot_id(addressee, 'Keys')}"

    def beacon(self, sender):
        return f"{self.prefix}/peer/{robot_id(sender, 'Keys')}/beacon"

    @property
    def all_beacons(self):
        return f"{self.prefix}/peer/*/beacon"

    @staticmethod
    def peer_sender_of(key: str) -> str:
        """The sender in a ``.../peer/<sender>/...`` key."""
        parts = key.split("/")
        return parts[parts.index("peer") + 1]

    @property
    def all_cmds(self):
        return f"{self.prefix}/robot/*/cmd"

    @property
    def all_scans(self):
        return f"{self.prefix}/robot/*/scan"

    @property
    def all_odoms(self):
        return f"{self.prefix}/robot/*/odom"

    @property
    def all_status(self):
        return f"{self.prefix}/robot/*/status"

    @property
    def all_maps(self):
        return f"{self.prefix}/robot/*/map"

    @property
    def all_links(self):
        return f"{self.prefix}/robot/*/links"

    @property
    def all_merges(self):
        return f"{self.prefix}/robot/*/merges"

    # world -> orchestrator only
    @property
    def truth(self):
        return f"{self.prefix}/truth"

    # a lockstep world at a snapshot boundary -> orchestrator, and its answer
    @property
    def hold(self):
        return f"{self.prefix}/control/hold"

    @property
    def release(self):
        return f"{self.prefix}/control/release"

    # orchestrator -> world: link faults and late robots, taken from the next tick on
    @property
    def link_faults(self):
        return f"{self.prefix}/control/link-fault"

    @property
    def spawns(self):
        return f"{self.prefix}/control/spawn"

    @property
    def restarts(self):
        return f"{self.prefix}/control/restart"

    # clusterslam ctl -> orchestrator (a queryable)
    @property
    def control(self):
        return f"{self.prefix}/control/ctl"

    # orchestrator -> everyone
    @property
    def stop(self):
        return f"{self.prefix}/control/stop"

    # liveliness tokens: declared once a process is subscribed and ready
    def alive(self, name):
        return f"{self.prefix}/alive/{name}"

    @property
    def all_alive(self):
        return f"{self.prefix}/alive/*"

    @staticmethod
    def robot_of(key: str) -> str:
        """The robot id in a robot-scoped key (``.../robot/<id>/<leaf>``)."""
        parts = key.split("/")
        return parts[parts.index("robot") + 1]
