"""Hand model (eqs 31-35 of the paper), contact models and the simulated true plant."""

from controller.plant.contact import CONTACT_KINDS, ContactKind, ContactParams
from controller.plant.hand import HandModel
from controller.plant.true_plant import (
    TruePlantParams,
    new_plant_state,
    new_rng,
    pack_plant_params,
    plant_advance,
    plant_reset,
)

__all__ = [
    "CONTACT_KINDS",
    "ContactKind",
    "ContactParams",
    "HandModel",
    "TruePlantParams",
    "new_plant_state",
    "new_rng",
    "pack_plant_params",
    "plant_advance",
    "plant_reset",
]
