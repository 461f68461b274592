"""EMG sources behind the ``EmgSource`` protocol.

``make_emg_source(url)`` builds one from a URL (``slider``, ``script:FILE.json``, ``lsl:NAME``,
``lsl-type:TYPE``, ``brainflow:BOARD``, ``serial://DEVICE``); :class:`EmgManager` holds the
active one, switches it at run time and runs the calibration flow. pylsl and brainflow are
imported only when an LSL or BrainFlow source is opened.
"""

from controller.devices.emg._stream import EmgSourceError, EnvelopeRecording, StreamEmgSource
from controller.devices.emg.brainflow import BrainFlowEmg
from controller.devices.emg.factory import KINDS, make_emg_source
from controller.devices.emg.lsl import LslEmg
from controller.devices.emg.manager import EmgConflictError, EmgManager
from controller.devices.emg.script import ScriptedEmg, synthetic_emg
from controller.devices.emg.serial_emg import SerialEmg
from controller.devices.emg.slider import SliderEmg

__all__ = [
    "KINDS",
    "BrainFlowEmg",
    "EmgConflictError",
    "EmgManager",
    "EmgSourceError",
    "EnvelopeRecording",
    "LslEmg",
    "ScriptedEmg",
    "SerialEmg",
    "SliderEmg",
    "StreamEmgSource",
    "make_emg_source",
    "synthetic_emg",
]
