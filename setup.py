"""Build hook: the wheel carries the built operator page (``web/dist`` -> ``server/web_dist``).

Everything else is in pyproject.toml. ``make web`` builds the page first; a wheel built
without it still installs and ``myohand serve`` then answers "the operator page is not built".
"""

from __future__ import annotations

import shutil
from pathlib import Path

from setuptools import setup
from setuptools.command.build_py import build_py

PAGE = Path(__file__).resolve().parent / "web" / "dist"


class BuildPyWithPage(build_py):
    """``build_py`` that also copies the built page into the ``server`` package."""

    def run(self) -> None:
        super().run()
        if getattr(self, "editable_mode", False):
            return  # an editable install serves web/dist from the checkout itself
        if not (PAGE / "index.html").is_file():
            self.warn(f"{PAGE}/index.html is missing: the wheel carries no operator page")
            return
        target = Path(self.build_lib) / "server" / "web_dist"
        shutil.copytree(PAGE, target, dirs_exist_ok=True, ignore=shutil.ignore_patterns(".built"))


setup(cmdclass={"build_py": BuildPyWithPage})
