"""myohand's control system: design, hot-path steps, plant, devices, runtime and trials.

Headless: nothing under ``controller`` imports fastapi, viser or ``server``.
"""

__version__ = "0.1.0"
