"""The observer takes a robot's status and merge reports only from that robot's own keys:
one naming another robot is a bad message, never stored (in a secure run the key is the
publisher's, by zenoh's access control)."""

import time
import uuid
from dataclasses import replace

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


def _until(condition, why: str, deadline: float) -> None:
    while not condition():
        assert time.monotonic() < deadline, why
        time.sleep(0.05)


def _publishers(session, keys: Keys, robot: str, deadline: float):
    """``robot``'s status and merge-report publishers, once the observer has subscribed."""
    pubs = session.declare_publisher(keys.status(robot)), session.declare_publisher(keys.merges(robot))
    _until(lambda: all(p.matching_status.matching for p in pubs), "the observer never subscribed", deadline)
    return pubs


def test_a_status_or_merge_report_naming_another_robot_is_a_bad_message():
    keys = Keys(f"t{uuid.uuid4().hex[:8]}")
    observer = Observer(keys, announce=False)
    try:
        with open_session(connect=[locators(observer.session)[0]]) as r2:
            deadline = time.monotonic() + WAIT_S
            status_pub, merges_pub = _publishers(r2, keys, "r2", deadline)
            for robot in ("r1", "r2"):  # a forged one, then r2's own
                status_pub.put(codec.encode(status(robot)))
                merges_pub.put(codec.encode(report(robot)))
            _until(
                lambda: observer.merges != [] and "r2" in observer.latest_status,
                "r2's own status and report never arrived",
                deadline,
            )
            status_pub.undeclare()
            merges_pub.undeclare()
        assert list(observer.latest_status) == ["r2"] and [m.robot for m in observer.merges] == ["r2"]
        assert observer.bad_messages == 2
    finally:
        observer.close()


def test_a_robot_of_the_roster_that_is_no_robot_of_the_run_reports_nothing():
    """bench hostile's finding: the fleet's extra member r3 put "committed" merge reports and
    statuses on its own keys, and they counted as the run's merges (successful transformations
    went from 2 to 5). An observer of r1 and r2 counts them as bad until r3 is admitted (a spawn)."""
    keys = Keys(f"t{uuid.uuid4().hex[:8]}")
    observer = Observer(keys, announce=False, robots=["r1", "r2"])
    try:
        with open_session(connect=[locators(observer.session)[0]]) as r3:
            deadline = time.monotonic() + WAIT_S
            status_pub, merges_pub = _publishers(r3, keys, "r3", deadline)
            status_pub.put(codec.encode(status("r3")))
            merges_pub.put(codec.encode(report("r3")))
            _until(lambda: observer.bad_messages >= 2, "r3's status and report never arrived", deadline)
            assert observer.latest_status == {} and observer.merges == []
            observer.admit("r3")
            merges_pub.put(codec.encode(report("r3")))
            _until(lambda: observer.merges != [], "r3's report never arrived once admitted", deadline)
            status_pub.undeclare()
            merges_pub.undeclare()
        assert [m.robot for m in observer.merges] == ["r3"] and observer.bad_messages == 2
    finally:
        observer.close()


def test_each_change_of_a_robot_s_explorer_state_or_its_reason_is_an_event():
    keys = Keys(f"t{uuid.uuid4().hex[:8]}")
    observer = Observer(keys, announce=False)
    steps = [
        (0.1, "looking", "looking around at the start: the laser sees little"),
        (0.2, "looking", "looking around at the start: the laser sees little"),
        (3.3, "exploring", "a frontier"),
        (9.0, "exploring", "approaching frontiers out of reach"),
        (12.5, "done", "no frontier left; back at the start"),
    ]
    try:
        with open_session(connect=[locators(observer.session)[0]]) as r2:
            deadline = time.monotonic() + WAIT_S
            status_pub, merges_pub = _publishers(r2, keys, "r2", deadline)
            for seq, (stamp, state, reason) in enumerate(steps):
                msg = status("r2")
                status_pub.put(
                    codec.encode(replace(msg, seq=seq, stamp=stamp, state=state, state_reason=reason))
                )
            _until(
                lambda: len(observer.status.get("r2", {})) == len(steps),
                "the statuses never arrived",
                deadline,
            )
            status_pub.undeclare()
            merges_pub.undeclare()
        assert [(e["t_s"], e["kind"], e["who"], e["detail"]) for e in observer.events] == [
            (stamp, "explorer", "r2", f"{state}: {reason}") for stamp, state, reason in steps if stamp != 0.2
        ]
    finally:
        observer.close()
