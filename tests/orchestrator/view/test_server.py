"""The live page's server on loopback (orchestrator/view/server.py) with a real observer
and no fleet: the page and its files, a robot's map as a PNG with its geometry, a 404 for
any path, robot or cluster that is not there, a 400 for a bad cursor, and the server still
answering after each; a port it cannot have is a one-line ViewError."""

import io
import socket
import urllib.error
import urllib.request
import uuid

import numpy as np
import pytest
from PIL import Image

from orchestrator.observer import Observer
from orchestrator.params import ViewParams
from orchestrator.view.feed import Feed
from orchestrator.view.server import ViewError, ViewServer
from protocol.keys import Keys
from protocol.messages import MapSnapshot
from worldsim.floorplan import load_world


@pytest.fixture
def served():
    observer = Observer(Keys(uuid.uuid4().hex[:12]), announce=False, commands=False)
    server = ViewServer("127.0.0.1", 0)
    feed = Feed(observer, ViewParams(), load_world("area1"), True, 10.0, robots=lambda: ["r1", "r2"])
    server.serve(feed)
    try:
        yield server, feed
    finally:
        server.close()
        observer.close()


def _get(server, path):
    """(status, headers, body) of GET ``path``."""
    try:
        with urllib.request.urlopen(server.url.rstrip("/") + path, timeout=10) as r:
            return r.status, dict(r.headers), r.read()
    except urllib.error.HTTPError as e:
        return e.code, dict(e.headers), e.read()


def test_the_page_and_its_files_are_served(served):
    server, _ = served
    status, headers, body = _get(server, "/")
    assert status == 200 and headers["Content-Type"].startswith("text/html") and b"/view.js" in body
    assert _get(server, "/view.js")[0] == 200 and _get(server, "/view.css")[0] == 200
    status, _, body = _get(server, "/world.json")
    assert status == 200 and b'"name":"area1"' in body and b'"walls":[[' in body


def test_no_fleet_heard_is_a_state_without_robots_heard(served):
    server, _ = served
    status, _, body = _get(server, "/state.json?since=0")
    assert status == 200 and b'"estimate":null' in body and b'"timeline":[]' in body


def test_a_robots_map_is_a_png_with_its_geometry_and_unknown_cells_transparent(served):
    server, feed = served
    occupancy = np.full((20, 30), -1, np.int8)
    occupancy[5:10, :] = 0
    occupancy[0, 0] = 100
    feed.offer_map("r1", MapSnapshot("r1", 7, 0.7, 0.05, (-1.0, -0.5), occupancy))
    status, headers, body = _get(server, "/map/r1.png")
    assert status == 200 and headers["Content-Type"] == "image/png"
    assert (headers["X-Origin-X"], headers["X-Origin-Y"], headers["X-Resolution"]) == (
        "-1.0000",
        "-0.5000",
        "0.050000",
    )
    assert (headers["X-Rows"], headers["X-Cols"], headers["X-Version"]) == ("20", "30", "1")
    image = np.asarray(Image.open(io.BytesIO(body)))
    assert image.shape == (20, 30, 2)
    grey, alpha = image[..., 0], image[..., 1]
    assert alpha[19, 0] == 255 and grey[19, 0] == 0  # row 0 (the lowest y) is the image's bottom
    assert (alpha[10:15] == 255).all() and (alpha[:5] == 0).all()
    assert _get(server, "/map/r1.png")[2] == body  # encoded once, served again


@pytest.mark.parametrize(
    "path",
    [
        "/nosuch",
        "/map/r2.png",
        "/map/../../etc/passwd.png",
        "/map/r1",
        "/cluster/r1.png",
        "/map/%00.png",
        "/state",
    ],
)
def test_anything_not_there_is_a_404_and_the_server_goes_on(served, path):
    server, _ = served
    assert _get(server, path)[0] == 404
    assert _get(server, "/state.json")[0] == 200


def test_a_bad_cursor_is_a_400(served):
    server, _ = served
    assert _get(server, "/state.json?since=-1")[0] == 400
    assert _get(server, "/state.json?since=x")[0] == 400
    assert _get(server, "/state.json?since=3")[0] == 200


def test_a_port_in_use_or_out_of_range_and_an_address_not_here_are_one_line_errors():
    with socket.socket() as holder:
        holder.bind(("127.0.0.1", 0))
        holder.listen()
        port = holder.getsockname()[1]
        with pytest.raises(ViewError, match=f"--view-port {port}: the port is in use on 127.0.0.1"):
            ViewServer("127.0.0.1", port)
    with pytest.raises(ViewError, match="--view-port 70000: out of range"):
        ViewServer("127.0.0.1", 70000)
    with pytest.raises(ViewError, match="--view-host 192.0.2.1 --view-port 0: cannot listen there"):
        ViewServer("192.0.2.1", 0)  # an address of no interface here (TEST-NET-1): nothing is sent


@pytest.mark.parametrize("every_s,served", [(1e6, "1"), (1e-9, "2")])
def test_a_newer_map_is_encoded_at_most_once_per_image_every_s(every_s, served):
    observer = Observer(Keys(uuid.uuid4().hex[:12]), announce=False, commands=False)
    server = ViewServer("127.0.0.1", 0)
    feed = Feed(observer, ViewParams(image_every_s=every_s), None, True, 10.0, robots=lambda: ["r1"])
    server.serve(feed)
    try:
        occupancy = np.zeros((4, 4), np.int8)
        feed.offer_map("r1", MapSnapshot("r1", 1, 0.1, 0.05, (0.0, 0.0), occupancy))
        assert _get(server, "/map/r1.png")[1]["X-Version"] == "1"
        feed.offer_map("r1", MapSnapshot("r1", 2, 0.2, 0.05, (0.0, 0.0), occupancy + 100))
        assert _get(server, "/map/r1.png")[1]["X-Version"] == served  # sooner: the last one
    finally:
        server.close()
        observer.close()
