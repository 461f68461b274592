"""EMG sources behind the ``EmgSource`` protocol."""

from controller.devices.emg.slider import SliderEmg

__all__ = ["SliderEmg"]
