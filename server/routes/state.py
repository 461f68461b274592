"""``GET /api/state``: the latest sample, the safety state and the controller in use."""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter

from server.deps import ConsoleDep, jsonable, problem_responses

router = APIRouter(tags=["state"], responses=problem_responses(503))


@router.get("/api/state", summary="Latest sample, safety and controller")
def state(console: ConsoleDep) -> dict[str, Any]:
    """``{"sample": {column: value} | null, "seq": int, "safety": {...}, "controller": {...}}``.

    ``seq`` is the sample's sequence number (-1 before the first tick); ``xi_true_nmm`` is
    null on real hardware. ``events`` lists the recent safety events, oldest first. ``trust``
    is the estimate's trust verdict and bias band now, ``hand_model`` the model in use
    (docs/identification.md).
    """
    latest = console.ring.latest()
    seq, sample = (latest[0], latest[1]) if latest is not None else (-1, None)
    return jsonable(
        {
            "sample": sample,
            "seq": seq,
            "safety": console.safety(),
            "controller": console.controller_info(),
            "trust": console.trust(),
            "hand_model": console.hand_model(),
            "events": console.events.recent(),
        }
    )
