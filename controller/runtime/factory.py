"""Devices by name: ``make_hand(url)`` and ``make_emg(url)``, backends imported lazily.

``sim`` is the simulated hand (``controller.devices.simulated``); ``serial://DEVICE`` (a path
or a pyserial URL such as ``serial://loop://``) is the serial hand
(``controller.devices.serial``). EMG URLs go to ``controller.devices.emg.factory``.
:class:`ConsoleSpec` and :func:`console_from_spec` build a whole console from such URLs.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from controller.devices.base import EmgSource, Hand
from controller.plant.true_plant import TruePlantParams
from controller.runtime.console import Console, ConsoleConfig


def make_hand(
    url: str, *, plant: TruePlantParams | None = None, seed: int = 0, dt_s: float = 0.001
) -> Hand:
    """Build (not open) the hand named by ``url``.

    Parameters
    ----------
    url : str
        ``"sim"`` or ``"serial://DEVICE"``.
    plant : TruePlantParams, optional
        Physics of the simulated hand (ignored for a serial hand).
    seed : int
        Seed of the simulated hand's noise.
    dt_s : float
        The loop's tick, s: the simulated hand steps its physics by exactly this.

    Raises
    ------
    ValueError
        An unknown kind or a malformed URL (the message names the accepted forms).
    """
    if not isinstance(url, str) or not url.strip():
        raise ValueError("hand must be 'sim' or 'serial://DEVICE'")
    url = url.strip()
    if url == "sim":
        from controller.devices.simulated import SimulatedHand

        return SimulatedHand(plant, dt_s=dt_s, seed=seed)
    if url.startswith("serial://"):
        from controller.devices.serial import SerialHand

        return SerialHand(url)
    raise ValueError(f"hand must be 'sim' or 'serial://DEVICE', got {url!r}")


def make_emg(url: str) -> EmgSource:
    """Build (not open) the EMG source named by ``url`` (``slider``, ``lsl:NAME``, ...).

    Raises
    ------
    ValueError
        A malformed or unknown URL.
    """
    from controller.devices.emg.factory import make_emg_source

    return make_emg_source(url)


@dataclass(frozen=True)
class ConsoleSpec:
    """A console described by device URLs (scripts and tests; the server uses its settings).

    Parameters
    ----------
    hand : str
        ``"sim"`` or ``"serial://DEVICE"`` (:func:`make_hand`).
    emg : str
        EMG source URL (``"slider"``, ...).
    config : ConsoleConfig
        Rates, design, set point, limits.
    plant : TruePlantParams
        The simulated hand's physics.
    seed : int
        Seed of the simulated hand's noise.
    """

    hand: str = "sim"
    emg: str = "slider"
    config: ConsoleConfig = field(default_factory=ConsoleConfig)
    plant: TruePlantParams = field(default_factory=TruePlantParams)
    seed: int = 0


def console_from_spec(spec: ConsoleSpec) -> Console:
    """The console a :class:`ConsoleSpec` describes (devices built, not opened); a factory
    for :class:`controller.runtime.process.ProcessConsole` as well."""
    hand = make_hand(spec.hand, plant=spec.plant, seed=spec.seed, dt_s=spec.config.dt_s)
    return Console(hand, make_emg(spec.emg), spec.config, plant=spec.plant)
