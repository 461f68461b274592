"""Python around the reference firmware: the simulated board (``firmware.sim``)."""
