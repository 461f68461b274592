"""The wheel carries the built operator page: installed into a fresh venv, ``myohand serve``
serves it (not "the operator page is not built")."""

from __future__ import annotations

import os
import subprocess
import sys
import sysconfig
import venv
import zipfile
from pathlib import Path

import httpx
import pytest

from bench._serve import spawn_serve

ROOT = Path(__file__).resolve().parents[2]


@pytest.mark.slow
def test_the_wheel_serves_the_operator_page(tmp_path: Path) -> None:
    if not (ROOT / "web" / "dist" / "index.html").is_file():
        pytest.fail("web/dist is not built: run `make web` first (make test does)")
    wheels = tmp_path / "wheels"
    # --no-build-isolation: setuptools from this venv, no download; the wheel cache is pip's.
    subprocess.run(
        [sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q",
         "-w", str(wheels), str(ROOT)],
        check=True, cwd=tmp_path, timeout=180,
    )  # fmt: skip
    (wheel,) = wheels.glob("myohand-*.whl")
    names = zipfile.ZipFile(wheel).namelist()
    assert "server/web_dist/index.html" in names
    assert any(n.startswith("server/web_dist/js/") for n in names)

    # A fresh venv; its dependencies come from this venv's site-packages through a .pth line
    # (pip would fetch the same wheels; this keeps the test offline and fast). The .pth adds
    # a plain directory, so this venv's editable myohand (a finder installed by a .pth there)
    # is not seen: only the wheel's copy can answer.
    fresh = tmp_path / "fresh"
    venv.create(fresh, with_pip=False)
    bin_dir = fresh / "bin"
    ask = "import sysconfig; print(sysconfig.get_path('purelib'))"
    purelib = Path(
        subprocess.run(
            [str(bin_dir / "python"), "-c", ask], check=True, capture_output=True, text=True
        ).stdout.strip()
    )
    (purelib / "_myohand_deps.pth").write_text(sysconfig.get_path("purelib") + "\n")
    subprocess.run(
        [sys.executable, "-m", "pip", "--python", str(bin_dir / "python"), "install", "-q",
         "--no-deps", "--no-index", str(wheel)],
        check=True, cwd=tmp_path, timeout=120,
    )  # fmt: skip
    where = subprocess.run(
        [str(bin_dir / "python"), "-c", "import server; print(server.__file__)"],
        check=True, capture_output=True, text=True, cwd=tmp_path,
    ).stdout.strip()  # fmt: skip
    assert where.startswith(str(fresh)), where

    env = {**os.environ, "PATH": f"{bin_dir}:{os.environ['PATH']}", "PYTHONPATH": ""}
    proc, url = spawn_serve(
        tmp_path / "data",
        tmp_path / "serve.log",
        env=env,
        command=[str(bin_dir / "myohand")],
        cwd=tmp_path,
    )
    try:
        page = httpx.get(url + "/", timeout=10)
        assert page.status_code == 200, page.text[:300]
        assert "not built" not in page.text and "<script" in page.text
        script = httpx.get(url + "/js/main.js", timeout=10)
        assert script.status_code == 200
    finally:
        proc.terminate()
        proc.wait(30)
