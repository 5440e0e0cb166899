"""The observer takes a robot's status and merge reports only from that robot's own keys:
one naming another robot is a bad message, never stored (in a secure run the key is the
publisher's, by zenoh's access control)."""

import time
import uuid

from orchestrator.observer import Observer
from protocol import codec
from protocol.keys import Keys
from protocol.messages import AgentStatus, MergeReport
from protocol.net import locators, open_session

WAIT_S = 10.0  # wall s a put may take to arrive


def status(robot: str) -> AgentStatus:
    return AgentStatus(
        robot, 7, 0.7, "exploring", (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), 10, 10, 7, 0, 0, 1.0, 50.0, 1
    )


def report(robot: str) -> MergeReport:
    return MergeReport(robot, 0.7, "committed", "r3", (0.0, 0.0, 0.0), 0.9, "edge 0123456789abcdef", 1.0)


def test_a_status_or_merge_report_naming_another_robot_is_a_bad_message():
    keys = Keys(f"t{uuid.uuid4().hex[:8]}")
    observer = Observer(keys, announce=False)
    try:
        with open_session(connect=[locators(observer.session)[0]]) as r2:
            status_pub, merges_pub = (
                r2.declare_publisher(keys.status("r2")),
                r2.declare_publisher(keys.merges("r2")),
            )
            deadline = time.monotonic() + WAIT_S
            while not (status_pub.matching_status.matching and merges_pub.matching_status.matching):
                assert time.monotonic() < deadline, "the observer never subscribed"
                time.sleep(0.05)
            for robot in ("r1", "r2"):  # a forged one, then r2's own
                status_pub.put(codec.encode(status(robot)))
                merges_pub.put(codec.encode(report(robot)))
            while len(observer.merges) < 1 or "r2" not in observer.latest_status:
                assert time.monotonic() < deadline, "r2's own status and report never arrived"
                time.sleep(0.05)
            status_pub.undeclare()
            merges_pub.undeclare()
        assert list(observer.latest_status) == ["r2"] and [m.robot for m in observer.merges] == ["r2"]
        assert observer.bad_messages == 2
    finally:
        observer.close()
