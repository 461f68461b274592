"""Scenario schema (the trial document), sample columns and the fast closed-loop simulator."""

from controller.sim.presets import PRESETS, preset
from controller.sim.samples import SAMPLE_COLUMNS, read_csv, samples_to_csv_text, write_csv
from controller.sim.scenario import Scenario, describe_errors, load_scenario
from controller.sim.simulate import SegmentSummary, SimResult, simulate

__all__ = [
    "PRESETS",
    "SAMPLE_COLUMNS",
    "Scenario",
    "SegmentSummary",
    "SimResult",
    "describe_errors",
    "load_scenario",
    "preset",
    "read_csv",
    "samples_to_csv_text",
    "simulate",
    "write_csv",
]
