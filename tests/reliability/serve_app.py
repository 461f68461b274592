"""Run the console app for the fuzz tests in its own process (``python serve_app.py PORT DIR``).

The app is ``server.app.create_app`` (which installs the security gate and ``/metrics``),
served by uvicorn as ``myohand serve`` does (loopback, ``ws_max_size`` 64 KiB). A separate
process keeps the test's own CPU work (hypothesis, schemathesis) from starving the control
loop through the GIL.
"""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Any

WS_MAX_SIZE_BYTES = 64 * 1024


def build_app(data_dir: Path, **overrides: Any) -> Any:
    """The console app exactly as ``myohand serve`` builds it (the gate and metrics included)."""
    from server.app import create_app
    from server.security import Security
    from server.settings import Settings

    settings = Settings(viser_port=0, data_dir=data_dir, **overrides)
    app = create_app(settings)
    assert isinstance(app.state.security, Security), "create_app must install the gate"
    assert hasattr(app.state, "metrics_registry"), "create_app must install /metrics"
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
