"""The 3D view's readout panel: grip, target, tendon tension, angle and a level bar."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Protocol

import viser


class _ValueHandle(Protocol):
    """A GUI readout: number inputs and the progress bar."""

    @property
    def value(self) -> float: ...


def _set_value(handle: _ValueHandle, value: float) -> None:
    """Assign a GUI readout (viser's setter is wider than its getter; mypy sees read-only)."""
    setattr(handle, "value", value)  # noqa: B010


@dataclass
class Readouts:
    """The panel's handles; :meth:`show` sets them from one sample."""

    grip: _ValueHandle
    target: _ValueHandle
    tension: _ValueHandle
    angle: _ValueHandle
    level: _ValueHandle

    @classmethod
    def build(cls, gui: viser.GuiApi) -> Readouts:
        """Create the panel (once, at start)."""
        with gui.add_folder("Grip"):
            level = gui.add_progress_bar(0.0, color="red")
            grip = gui.add_number("grip (N·mm)", 0.0, disabled=True, step=0.1)
            target = gui.add_number("target (N·mm)", 0.0, disabled=True, step=0.1)
            tension = gui.add_number("tendon (N)", 0.0, disabled=True, step=0.01)
            angle = gui.add_number("angle (rad)", 0.0, disabled=True, step=0.001)
        return cls(grip=grip, target=target, tension=tension, angle=angle, level=level)

    def show(
        self,
        *,
        grip_nmm: float,
        alpha_nmm: float,
        theta_rad: float,
        r_mm: float,
        full_scale_nmm: float,
    ) -> None:
        """Grip and target (N·mm, target ``-alpha``), tension ``grip / r`` (N), angle (rad,
        unchanged when NaN) and the level in percent of full scale."""
        _set_value(self.grip, round(grip_nmm, 1))
        _set_value(self.target, round(-alpha_nmm, 1) if math.isfinite(alpha_nmm) else 0.0)
        _set_value(self.tension, round(grip_nmm / r_mm, 2))
        if math.isfinite(theta_rad):
            _set_value(self.angle, round(theta_rad, 3))
        _set_value(self.level, round(100.0 * min(max(grip_nmm / full_scale_nmm, 0.0), 1.0)))
