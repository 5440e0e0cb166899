"""``clusterslam router``: a zenoh router process routes between clients that link only to
it (on loopback), and stops on SIGTERM."""

import signal
import subprocess
import time
import uuid

import pytest

from protocol.net import Links, open_session

pytestmark = pytest.mark.integration

WAIT_S = 10.0  # wall s any one awaited thing may take


def _listening_on(router: subprocess.Popen) -> str:
    """The router's endpoint, from its first log line (``router: listening on EP``)."""
    line = router.stderr.readline()  # bounded: the router writes it or exits, within WAIT_S
    assert line.startswith("router: listening on "), line
    return line.split()[-1]


def test_a_router_routes_between_its_clients_and_stops_on_sigterm(procs):
    router = procs.start(
        "-m", "orchestrator.cli", "router", "--listen", "tcp/127.0.0.1:0",
        stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    endpoint = _listening_on(router)
    key = f"test/{uuid.uuid4().hex}/x"
    client = Links(client=True)
    with (
        open_session(connect=[endpoint], links=client) as a,
        open_session(connect=[endpoint], links=client) as b,
    ):
        got = []
        sub = b.declare_subscriber(key, lambda s: got.append(s.payload.to_bytes()))
        pub = a.declare_publisher(key)
        deadline = time.monotonic() + WAIT_S
        while not pub.matching_status.matching and time.monotonic() < deadline:
            time.sleep(0.05)
        for i in range(5):
            pub.put(f"{i}")
        while len(got) < 5 and time.monotonic() < deadline:
            time.sleep(0.05)
        assert got == [b"0", b"1", b"2", b"3", b"4"]  # clients: only through the router
        pub.undeclare()
        sub.undeclare()
    router.send_signal(signal.SIGTERM)
    assert router.wait(timeout=WAIT_S) == 0
    assert "router: stopped" in router.stderr.read()
