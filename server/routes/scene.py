"""Moved to :mod:`server.view.routes`; kept until ``server.app`` imports it from there."""

from server.view.routes import make_source, router

__all__ = ["make_source", "router"]
