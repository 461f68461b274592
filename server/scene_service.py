"""Moved to :mod:`server.view.service`; kept until ``server.app`` imports it from there."""

from server.view.service import SceneService, make_scene

__all__ = ["SceneService", "make_scene"]
