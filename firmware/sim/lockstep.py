"""A host that talks to the simulated board over its real pty in lockstep.

Every call advances the board by whole slices, so timings at the pins are exact and nothing
depends on the machine's speed (the tests and the cycle-budget bench use it; a console uses
the paced :meth:`firmware.sim.SimulatedBoard.run` instead).
"""

from __future__ import annotations

import contextlib
import os
import tty
from collections.abc import Callable

from controller.devices.serial.protocol import Encoder, FrameParser, Message, decode_message
from firmware.sim.board import SimulatedBoard

BYTE_S = 10e-6
"""One UART byte at 1 Mbaud, 8N1."""
TICK_S = 1e-3
"""The firmware's control tick."""


class LockstepHost:
    """The host end of the board's pty; every call advances the board by whole slices.

    ``send`` writes a frame now (board time ``t``); the board takes it at its next slice and
    the UART delivers its last byte at ``t + len(frame) * BYTE_S`` — :meth:`send` returns that
    arrival time.
    """

    def __init__(self, board: SimulatedBoard) -> None:
        self.board = board
        path = board.open_port()
        self.fd = os.open(path, os.O_RDWR | os.O_NOCTTY | os.O_NONBLOCK)
        tty.setraw(self.fd)
        self.parser = FrameParser()
        self.seq = 0
        self.received: list[Message] = []

    @property
    def now_s(self) -> float:
        return self.board.board_time_s

    def send(self, msg: Message) -> float:
        """Write ``msg``; returns the board time its last byte reaches the firmware."""
        self.seq = (self.seq + 1) % 256
        frame = msg.encode(self.seq)
        assert os.write(self.fd, frame) == len(frame)
        return self.now_s + len(frame) * BYTE_S

    def _drain(self) -> list[Message]:
        out: list[Message] = []
        while True:
            try:
                data = os.read(self.fd, 65536)
            except BlockingIOError:
                break
            if not data:
                break
            out.extend(decode_message(f) for f in self.parser.feed(data))
        self.received.extend(out)
        return out

    def run(
        self, seconds: float, *, each_tick: Callable[[], object] | None = None
    ) -> list[Message]:
        """Step the board ``seconds``; ``each_tick`` runs once per millisecond of board time."""
        messages: list[Message] = []
        end = self.now_s + seconds
        next_tick = self.now_s
        for _ in range(int(seconds / self.board.slice_s) + 2):
            if self.now_s >= end - 1e-9:
                break
            if each_tick is not None and self.now_s >= next_tick - 1e-9:
                each_tick()
                next_tick += TICK_S
            self.board.step()
            messages.extend(self._drain())
        return messages

    def encoders(self, messages: list[Message]) -> list[Encoder]:
        return [m for m in messages if isinstance(m, Encoder)]

    def close(self) -> None:
        with contextlib.suppress(OSError):
            os.close(self.fd)
