"""``GET /metrics``: the console's Prometheus metrics (text exposition format).

The registry is ``app.state.metrics_registry`` (built by :func:`server.metrics.install_metrics`);
the collector reads the live stats at scrape time. Open like the other reads (no token).
"""

from __future__ import annotations

from fastapi import APIRouter, HTTPException, Request, status
from fastapi.responses import Response
from prometheus_client import CONTENT_TYPE_LATEST, CollectorRegistry, generate_latest

router = APIRouter(tags=["metrics"])


@router.get(
    "/metrics",
    summary="Prometheus metrics",
    response_class=Response,
    responses={200: {"content": {"text/plain": {}}, "description": "text exposition format"}},
)
def metrics(request: Request) -> Response:
    """Loop timing, websocket clients and drops, safety trips, link errors, refusals."""
    registry = getattr(request.app.state, "metrics_registry", None)
    if not isinstance(registry, CollectorRegistry):
        raise HTTPException(status.HTTP_503_SERVICE_UNAVAILABLE, "metrics are not configured")
    return Response(generate_latest(registry), media_type=CONTENT_TYPE_LATEST)
