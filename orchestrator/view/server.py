"""The live page's HTTP server: the standard library's ``ThreadingHTTPServer`` on a daemon
thread of the observing process, bound before anything of the run starts (a port in use is
a one-line error then; a ``--netns`` run binds it before it enters its namespace, so the
page stays reachable from the host).

``/`` the page, ``/view.js`` and ``/view.css`` its code, ``/world.json`` the floor plan,
``/state.json?since=N`` the state (timeline entries from index N), ``/map/<robot>.png`` a
robot's latest map, ``/cluster/<frame>.png`` a cluster's merged map (geometry in the
``X-*`` headers). Anything else is a 404, a bad query a 400; an error while answering is a
500 and the server goes on.
"""

from __future__ import annotations

import errno
import json
import socket
import sys
import threading
from http import HTTPStatus
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path
from urllib.parse import parse_qs, urlsplit

from protocol.schema import ROBOT_ID_RE

STATIC = Path(__file__).with_name("static")
PAGES = {
    "/": ("index.html", "text/html"),
    "/view.js": ("view.js", "text/javascript"),
    "/view.css": ("view.css", "text/css"),
}


class ViewError(Exception):
    """The page cannot be served there (one line naming the flag)."""


class _Server(ThreadingHTTPServer):
    daemon_threads = True
    feed = None  # set by ViewServer.serve


class _Server6(_Server):
    address_family = socket.AF_INET6


class ViewServer:
    """Bound at construction (ViewError if it cannot be); ``serve(feed)`` starts answering."""

    def __init__(self, host: str, port: int):
        try:
            self.httpd = (_Server6 if ":" in host else _Server)((host, port), _Handler)
        except OverflowError:
            raise ViewError(f"--view-port {port}: out of range (0-65535)") from None
        except socket.gaierror as e:
            raise ViewError(f"--view-host {host}: no such address ({e.strerror})") from None
        except OSError as e:
            if e.errno == errno.EADDRINUSE:
                raise ViewError(f"--view-port {port}: the port is in use on {host}") from None
            raise ViewError(
                f"--view-host {host} --view-port {port}: cannot listen there ({e.strerror or e})"
            ) from None
        self.host, self.port = host, self.httpd.server_address[1]
        self.thread: threading.Thread | None = None

    @property
    def url(self) -> str:
        host = f"[{self.host}]" if ":" in self.host else self.host
        return f"http://{host}:{self.port}/"

    def serve(self, feed) -> None:
        self.httpd.feed = feed
        self.thread = threading.Thread(target=self.httpd.serve_forever, name="view", daemon=True)
        self.thread.start()

    def close(self) -> None:
        if self.thread is not None:
            self.httpd.shutdown()
            self.thread.join()
        self.httpd.server_close()


class _Handler(BaseHTTPRequestHandler):
    server_version = "clusterslam-view"

    def log_message(self, format, *args):  # noqa: A002 (the base class's name)
        pass  # a page asks several times a second: no line per request

    def do_GET(self):  # noqa: N802 (the base class's name)
        try:
            self._answer()
        except (BrokenPipeError, ConnectionResetError):
            pass  # the page went away mid-answer
        except Exception as e:  # a bug must not end the server, nor the run
            print(f"view: error answering {self.path}: {type(e).__name__}: {e}", file=sys.stderr)
            self._send(HTTPStatus.INTERNAL_SERVER_ERROR, b"internal error\n", "text/plain")

    def _answer(self) -> None:
        url = urlsplit(self.path)
        feed, path = self.server.feed, url.path
        if path in PAGES:
            name, kind = PAGES[path]
            return self._send(HTTPStatus.OK, (STATIC / name).read_bytes(), kind + "; charset=utf-8")
        if path == "/world.json":
            return self._json(feed.world())
        if path == "/state.json":
            since = parse_qs(url.query).get("since", ["0"])[-1]
            if not since.isdigit():
                return self._send(HTTPStatus.BAD_REQUEST, b"since: expected a whole number\n", "text/plain")
            return self._json(feed.state(int(since)))
        for prefix, image in (("/map/", feed.map_image), ("/cluster/", feed.cluster_image)):
            name = path.removeprefix(prefix).removesuffix(".png")
            if path.startswith(prefix) and path.endswith(".png") and ROBOT_ID_RE.match(name):
                got = image(name)
                if got is not None:
                    png, headers = got
                    return self._send(HTTPStatus.OK, png, "image/png", headers)
        return self._send(HTTPStatus.NOT_FOUND, b"not found\n", "text/plain")

    def _json(self, value) -> None:
        self._send(HTTPStatus.OK, json.dumps(value, separators=(",", ":")).encode(), "application/json")

    def _send(self, status: HTTPStatus, body: bytes, kind: str, headers: dict | None = None) -> None:
        self.send_response(status)
        self.send_header("Content-Type", kind)
        self.send_header("Content-Length", str(len(body)))
        self.send_header("Cache-Control", "no-store")
        for name, value in (headers or {}).items():
            self.send_header(name, value)
        self.end_headers()
        self.wfile.write(body)
