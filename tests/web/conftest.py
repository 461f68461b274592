"""Fixtures of the browser tests: one ``myohand serve`` per test module, one Chromium.

The helpers live beside this file in ``web_page_tools`` (put on ``sys.path`` here, since the
suite runs with ``--import-mode=importlib``).
"""

from __future__ import annotations

import sys
from collections.abc import Iterator
from pathlib import Path

import pytest
from playwright.sync_api import Browser, sync_playwright

sys.path.insert(0, str(Path(__file__).resolve().parent))

from web_page_tools import CHROMIUM, CHROMIUM_ARGS, running_server


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[str]:
    """Base URL of a running ``myohand serve`` (simulated hand, slider EMG, fresh data dir)."""
    with running_server(tmp_path_factory.mktemp("data")) as base:
        yield base


@pytest.fixture(scope="session")
def browser() -> Iterator[Browser]:
    """Debian's Chromium, headless (``MYOHAND_CHROMIUM`` overrides the path); one for all the
    browser tests, each of which opens a context of its own."""
    if not Path(CHROMIUM).exists():
        pytest.fail(f"Chromium not found at {CHROMIUM} (set MYOHAND_CHROMIUM or `make chromium`)")
    with sync_playwright() as p:
        b = p.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
        try:
            yield b
        finally:
            b.close()
