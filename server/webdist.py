"""Where the built operator page is: a checkout's ``web/dist`` or the wheel's copy.

``make web`` builds the page into ``web/dist`` (served from a checkout and an editable
install); a wheel carries the same files as ``server/web_dist`` (``setup.py``).
"""

from __future__ import annotations

from pathlib import Path

SOURCE_DIST = Path(__file__).resolve().parent.parent / "web" / "dist"
PACKAGED_DIST = Path(__file__).resolve().parent / "web_dist"


def web_dist() -> Path:
    """The checkout's ``web/dist`` when it holds ``index.html``, else the packaged copy when it
    does, else ``web/dist`` (so the "not built" page names what to build)."""
    for candidate in (SOURCE_DIST, PACKAGED_DIST):
        if (candidate / "index.html").is_file():
            return candidate
    return SOURCE_DIST
