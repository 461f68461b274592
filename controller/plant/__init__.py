"""Hand model (eqs 31-35 of the paper), contact models and the simulated true plant."""

from controller.plant.hand import HandModel

__all__ = ["HandModel"]
