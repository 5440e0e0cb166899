"""The live view of a run: a page served by the process that observes the run (``run
--view``, ``replay --view``, ``clusterslam view``), drawn from what that process already
receives. ``state`` builds what the page shows (pure), ``feed`` reads it from the observer,
``server`` serves it over HTTP (the standard library's); the page itself is ``static/``
(plain JS and canvases, nothing from the network).

Entry: ``server.ViewServer(host, port).serve(feed.Feed(...))`` (the run's), and
``attach.main`` (``clusterslam view --run RUN``)."""

from protocol.flags import Flag

VIEW_FLAGS = (
    Flag(
        "--view-port",
        "view.port",
        "the live page's port (0: a free one, printed at the start)",
        metavar="PORT",
    ),
    Flag(
        "--view-host",
        "view.host",
        "the address the live page listens on (anything but loopback shows the run to the network)",
        metavar="HOST",
    ),
)
