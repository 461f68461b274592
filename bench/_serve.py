"""``myohand serve`` as a subprocess for the benchmarks that need a whole server (soak,
durability): free loopback ports, start-up until ``/api/health`` answers."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Mapping, Sequence
from pathlib import Path

import httpx

ROOT = Path(__file__).resolve().parents[1]


def free_port() -> int:
    """A free loopback TCP port (free when asked; bind it soon)."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def spawn_serve(
    data_dir: Path,
    log_path: Path,
    *,
    viser: bool = False,
    env: Mapping[str, str] | None = None,
    new_session: bool = False,
    timeout_s: float = 60.0,
    args: Sequence[str] = (),
    log_level: str = "warning",
    command: Sequence[str] | None = None,
    cwd: Path = ROOT,
) -> tuple[subprocess.Popen[bytes], str]:
    """Start ``myohand serve`` on free loopback ports and wait until ``/api/health`` is 200.

    Parameters
    ----------
    data_dir, log_path : Path
        Its ``--data-dir``; where its output is appended.
    viser : bool
        Serve the 3D view too (on another free port); off: ``--viser-port 0``.
    env : mapping, optional
        Its environment (default: this process's).
    new_session : bool
        Its own process group, so that ``os.killpg`` takes its children (the loop process,
        the fast-trial worker) too.
    timeout_s : float
        Longest start-up, s.
    args : sequence of str
        More ``myohand serve`` options (e.g. ``["--token", T]``).
    log_level : str
        Its ``--log-level`` (``info`` writes the access log).
    command, cwd : optional
        The ``myohand`` to run (default ``python -m server.cli`` of this interpreter) and its
        working directory (default the checkout).

    Returns
    -------
    (process, base URL ``http://127.0.0.1:PORT``)

    Raises
    ------
    RuntimeError
        It exited, or did not answer within ``timeout_s`` (then it is killed), with the end of
        its log.
    """
    port = free_port()
    cmd = [
        *(command or (sys.executable, "-m", "server.cli")),
        "serve", "--host", "127.0.0.1", "--port", str(port),
        "--viser-port", str(free_port() if viser else 0), "--data-dir", str(data_dir),
        "--log-level", log_level, *args,
    ]  # fmt: skip
    with log_path.open("ab") as log:
        proc = subprocess.Popen(
            cmd,
            cwd=cwd,
            stdout=log,
            stderr=subprocess.STDOUT,
            env=dict(env) if env is not None else None,
            start_new_session=new_session,
        )
    base = f"http://127.0.0.1:{port}"
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise RuntimeError(f"myohand serve exited: {log_path.read_text()[-1000:]}")
        try:
            if httpx.get(f"{base}/api/health", timeout=1.0).status_code == 200:
                return proc, base
        except httpx.HTTPError:
            pass
        time.sleep(0.2)
    if new_session:
        os.killpg(proc.pid, signal.SIGKILL)
    else:
        proc.kill()
    proc.wait(20.0)
    raise RuntimeError(
        f"myohand serve did not answer /api/health within {timeout_s:g} s: "
        f"{log_path.read_text()[-1000:]}"
    )
