"""Live dashboard: a browser page with the IMU's 3D model, time plots, RMS and health tables.

:mod:`.server` holds the pure core (bus messages → decimated display events), the bounded
per-client queues, the HTTP/Server-Sent-Events server and the service that ties them to the bus;
:mod:`.cli` adds ``triax dashboard``. The page itself is in ``static/`` (hand-written HTML, JS and
CSS, no build step, nothing fetched from the internet). See docs/dashboard.md.
"""

from triax.services.evaluate.dashboard.server import (
    ClientQueue,
    DashboardConfig,
    DashboardCore,
    DashboardService,
    make_http_server,
)

__all__ = ["ClientQueue", "DashboardConfig", "DashboardCore", "DashboardService",
           "make_http_server"]
