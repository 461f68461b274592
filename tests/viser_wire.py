"""What viser's browser client sends, for the tests of the 3D view and its gate."""

from __future__ import annotations

from typing import Any

import msgspec

CAMERA: dict[str, Any] = {
    "type": "ViewerCameraMessage",
    "wxyz": [1.0, 0.0, 0.0, 0.0],
    "position": [0.2, -0.26, 0.2],
    "fov": 1.0,
    "near": 0.01,
    "far": 100.0,
    "image_height": 480,
    "image_width": 640,
    "look_at": [0.0, 0.0, 0.05],
    "up_direction": [0.0, 0.0, 1.0],
}
"""The message viser's client sends when its camera moves (``type`` = the class name)."""


def camera_message() -> bytes:
    """:data:`CAMERA` as the client sends it (a msgpack map)."""
    return msgspec.msgpack.encode(CAMERA)
