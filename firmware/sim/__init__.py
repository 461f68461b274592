"""The simulated board: the firmware ELF on simavr with the hand's plant on its pins."""

from firmware.sim.board import Board, BoardError, PinReport, SimulatedBoard

__all__ = ["Board", "BoardError", "PinReport", "SimulatedBoard"]
