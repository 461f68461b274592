"""Device seams: the ``Hand`` and ``EmgSource`` protocols and their implementations.

Backends are chosen by name and imported lazily (python-can's pattern), so an optional
driver (pylsl, brainflow) is only needed when it is used.
"""

from controller.devices.base import EmgReading, EmgSource, Hand, HandReading, HandStatus

__all__ = ["EmgReading", "EmgSource", "Hand", "HandReading", "HandStatus"]
