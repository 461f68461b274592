"""myohand's control system: design, hot-path steps, plant, devices, runtime and trials.

Headless: nothing under ``controller`` imports fastapi, viser or ``server``.
"""

from importlib.metadata import version

__version__ = version("myohand")
"""The installed distribution's version (``pyproject.toml`` is its one source)."""
