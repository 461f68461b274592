"""Mailbox: FIFO order, cheap empty drain, bounded, completion signalling."""

from __future__ import annotations

import threading

import pytest

from controller.runtime.mailbox import Estop, Mailbox, Release, Reset


def test_fifo_and_empty_drain() -> None:
    box = Mailbox()
    assert box.drain() == ()
    a, b, c = Release(), Estop(cause="x"), Reset()
    for cmd in (a, b, c):
        box.post(cmd)
    assert len(box) == 3
    assert box.drain() == (a, b, c)
    assert box.drain() == ()


def test_bounded() -> None:
    box = Mailbox(maxlen=2)
    box.post(Release())
    box.post(Release())
    with pytest.raises(OverflowError, match="2 pending"):
        box.post(Release())


def test_wait_reports_completion_and_errors() -> None:
    cmd = Release()
    assert not cmd.wait(0.01)
    cmd.error = ValueError("refused")

    def apply() -> None:
        cmd.done.set()

    t = threading.Thread(target=apply)
    t.start()
    t.join()
    with pytest.raises(ValueError, match="refused"):
        cmd.wait(1.0)


def test_posts_from_many_threads_are_all_delivered() -> None:
    box = Mailbox(maxlen=10_000)
    threads = [
        threading.Thread(target=lambda: [box.post(Release()) for _ in range(500)]) for _ in range(8)
    ]
    for t in threads:
        t.start()
    got = 0
    while any(t.is_alive() for t in threads):
        got += len(box.drain())
    for t in threads:
        t.join()
    got += len(box.drain())
    assert got == 4000
