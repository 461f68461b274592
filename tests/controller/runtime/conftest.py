"""Fixtures for the runtime tests: a fake clock, and consoles on the simulated hand."""

from __future__ import annotations

from collections.abc import Callable, Iterator

import pytest

from controller.core.setpoint import SetpointParams
from controller.devices.emg.slider import SliderEmg
from controller.devices.simulated import SimulatedHand
from controller.plant.true_plant import TruePlantParams
from controller.runtime.console import Console, ConsoleConfig
from controller.runtime.supervisor import SafetyLimits


class FakeClock:
    """A clock that only moves when the loop sleeps (or a test advances it)."""

    def __init__(self, start_s: float = 100.0) -> None:
        self.t = start_s
        self.sleeps: list[float] = []

    def __call__(self) -> float:
        return self.t

    def sleep(self, dt_s: float) -> None:
        self.sleeps.append(dt_s)
        self.t += max(0.0, dt_s)

    def advance(self, dt_s: float) -> None:
        self.t += dt_s


@pytest.fixture
def clock() -> FakeClock:
    return FakeClock()


ConsoleMaker = Callable[..., Console]


@pytest.fixture
def make_console(clock: FakeClock) -> Iterator[ConsoleMaker]:
    """Build opened consoles on a simulated hand and a slider, driven by the fake clock."""
    made: list[Console] = []

    def make(
        *,
        plant: TruePlantParams | None = None,
        limits: SafetyLimits | None = None,
        setpoint: SetpointParams | None = None,
        hand: object | None = None,
        emg: object | None = None,
        rate_hz: float = 1000.0,
    ) -> Console:
        config = ConsoleConfig(
            rate_hz=rate_hz,
            spin_s=0.0,
            limits=limits if limits is not None else SafetyLimits(),
            setpoint=setpoint if setpoint is not None else SetpointParams(),
        )
        plant_params = plant if plant is not None else TruePlantParams()
        console = Console(
            hand if hand is not None else SimulatedHand(plant_params, dt_s=1.0 / rate_hz),  # type: ignore[arg-type]
            emg if emg is not None else SliderEmg(),  # type: ignore[arg-type]
            config,
            plant=plant_params,
            clock=clock,
            sleep=clock.sleep,
        )
        console.open()
        made.append(console)
        return console

    yield make
    for console in made:
        console.stop()
