"""Run the console app for the fuzz tests in its own process (``python serve_app.py PORT DIR``).

The app is ``server.app.create_app`` with the security gate and ``/metrics`` installed when
``create_app`` does not install them itself, served by uvicorn as ``myohand serve`` does
(loopback, ``ws_max_size`` 64 KiB). A separate process keeps the test's own CPU work
(hypothesis, schemathesis) from starving the control loop through the GIL.
"""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Any

from starlette.routing import Mount

WS_MAX_SIZE_BYTES = 64 * 1024


def build_app(data_dir: Path, **overrides: Any) -> Any:
    """The console app with the security gate and metrics (installed here if missing)."""
    from server.app import create_app
    from server.metrics import install_metrics
    from server.security import install_security
    from server.settings import Settings

    settings = Settings(viser_port=0, data_dir=data_dir, **overrides)
    app = create_app(settings)
    if not hasattr(app.state, "security"):
        install_security(app, settings)
    if not hasattr(app.state, "metrics_registry"):
        install_metrics(app)
    # Routers included after create_app sit behind its catch-all mount of the page at "/":
    # keep that mount last so /api/operator and /metrics are reached.
    mounts = [r for r in app.router.routes if isinstance(r, Mount) and r.path == ""]
    for mount in mounts:
        app.router.routes.remove(mount)
        app.router.routes.append(mount)
    return app


def main(argv: list[str]) -> int:
    import uvicorn

    port, data_dir = int(argv[0]), Path(argv[1])
    app = build_app(data_dir, port=port)
    uvicorn.run(
        app,
        host="127.0.0.1",
        port=port,
        log_level="warning",
        ws_max_size=WS_MAX_SIZE_BYTES,
        lifespan="on",
    )
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
