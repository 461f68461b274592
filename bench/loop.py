"""Loop timing under load, and EMG command to telemetry latency (issues 3 and 6).

In one run, at 1 kHz:

1. ``bare``: the loop's own pacer (same hybrid sleep, same GIL switch interval) with no work,
   on a thread of this process pinned to the CPU the loop process gets by default
   (``Settings.loop_cpu="auto"``: the highest one), kept out of its idle states as the
   server keeps it (``MYOHAND_LOOP_CPU_IDLE``, default ``poll``) — the baseline;
2. ``idle``: the console server (uvicorn on a thread, the control loop, the viser view), no
   clients;
3. ``clients20``: the same with 20 telemetry websocket clients and one viser client, all in a
   separate process (as browsers would be); one of the clients also sends an EMG level every
   150 ms and times the first ``samples`` frame showing the new target ``alpha``;
4. ``clients50``: the same with 50 clients (issue 6's load).

Phases 2-4 run for each mode of ``MYOHAND_BENCH_LOOP_MODES`` (default all three):

- ``process`` (prefix ``process_``): the default console, the loop in its own process on a
  CPU of its own; the server's threads — and so the client process it starts, as browsers
  on the other cores of a lab PC — run on the other CPUs;
- ``process-os`` (prefix ``process_os_``): the loop in its own process, placed by the OS
  (``loop_cpu="off"``);
- ``thread`` (no prefix): the loop as a thread of the server (``loop_process=False``).

In ``process`` mode the server runs in three variants of the telemetry (issue 14), one after
the other in the same run, so the new figures have their baseline beside them:

- ``legacy`` (prefix ``process_legacy_``): frames on the period only, JSON clients — the
  server and clients as they were before issue 14;
- ``pushjson`` (prefix ``process_pushjson_``): push on command, JSON clients;
- the default (no extra prefix): push on command and binary frames (``?format=binary``);

with ``..._emg_to_frame_p50_over_legacy`` / ``_p95_over_legacy`` the ratios of each to the
legacy figure of the same client count. In every loaded phase one client also speaks the
page's part of the latency budget (``clock`` and ``latency`` messages; its "drawn" time is
when it has decoded the frame), and the budget the server then reports is a figure too:
``..._latency_<stage>_p50_ms`` / ``_p95_ms`` per stage (``server.latency``) and
``..._latency_total_p50_ms``. ``MYOHAND_BENCH_LOOP_VARIANTS`` (default
``legacy,pushjson,binary``) picks the variants.

Each phase lasts ``PHASE_S``; lateness percentiles are over the phase's ticks. Where the OS
allows SCHED_FIFO (root or CAP_SYS_NICE), everything runs again with the loop thread (and
the bare pacer) at real-time priority (``MYOHAND_LOOP_RT_PRIORITY``); those figures are
``rt_*``. Goals: ``process_clients20_lateness_p99_ms <= 1.5 x bare`` (issue 3),
``emg_to_frame_p95_ms <= 40``, ``process_clients50_overruns`` no more than the bare loop's
(issue 6); ``process_clients20_emg_to_frame_p95_ms <= 25`` and
``process_clients50_emg_to_frame_p95_ms <= 40`` with the lateness within 1.5 x bare (issue 14).

``MYOHAND_BENCH_LOOP_RT`` (``1``; ``0`` skips the real-time runs, ``only`` runs just them).

``python -m bench.loop --clients N --port P --viser-port V --seconds S`` is the client process.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import resource
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

from bench._serve import free_port
from server.settings import Settings

PHASE_S = 5.0
N_CLIENTS = (20, 50)
MODES = tuple(
    m.strip()
    for m in os.environ.get("MYOHAND_BENCH_LOOP_MODES", "process,process-os,thread").split(",")
    if m.strip()
)
_MODE_SETTINGS: dict[str, tuple[str, dict[str, Any]]] = {
    "process": ("process_", {"loop_process": True, "loop_cpu": "auto"}),
    "process-os": ("process_os_", {"loop_process": True, "loop_cpu": "off"}),
    "thread": ("", {"loop_process": False}),
}
"""Mode: (figure prefix, the settings that make it)."""
_VARIANTS: dict[str, tuple[str, bool, str]] = {
    "legacy": ("legacy_", False, "json"),
    "pushjson": ("pushjson_", True, "json"),
    "binary": ("", True, "binary"),
}
"""Telemetry variant: (figure prefix, ``ws_push_on_command``, the clients' frame format)."""
VARIANTS = tuple(
    v.strip()
    for v in os.environ.get("MYOHAND_BENCH_LOOP_VARIANTS", "legacy,pushjson,binary").split(",")
    if v.strip()
)
RUN_RT = os.environ.get("MYOHAND_BENCH_LOOP_RT", "1")
"""``1``: normal and real-time runs (where allowed); ``0``: normal only; ``only``: RT only."""
RATE_HZ = 1000.0
# The same switch interval as the server (Settings.gil_switch_interval_s, env overrides both).
SWITCH_INTERVAL_S = float(os.environ.get("MYOHAND_GIL_SWITCH_INTERVAL_S", "5e-5"))
RT_PRIORITY = 50
"""SCHED_FIFO priority of the ``rt_`` runs (only when the OS allows it)."""


def _p(values: np.ndarray, q: float) -> float:
    return float(np.percentile(values, q)) if values.size else float("nan")


CPU_IDLE = os.environ.get("MYOHAND_LOOP_CPU_IDLE") or str(
    Settings.model_fields["loop_cpu_idle"].default
)
"""``Settings.loop_cpu_idle`` of the servers these benchmarks start (the env var, else the
server's default), which the bare pacer's CPU gets too."""


def bare_loop(
    seconds: float, rt_priority: int = 0, cpu_idle: str = CPU_IDLE, spin_s: float = 2e-4
) -> tuple[np.ndarray, int]:
    """Lateness (s) of every tick and the overruns of a pacer doing nothing, on the CPU the
    loop process gets by default, kept out of its idle states as the server keeps it
    (``cpu_idle="poll"``, where the OS allows; :class:`controller.runtime.cpuidle.CpuIdleHold`).
    ``spin_s``: the pacer's busy-wait before each deadline (the loop's; 0 = sleep only)."""
    from controller.runtime.cpuidle import CpuIdleHold
    from controller.runtime.loop import Pacer
    from controller.runtime.process import plan_loop_cpu

    cpu, isolated = plan_loop_cpu("auto")
    hold = CpuIdleHold(cpu) if cpu is not None and isolated and cpu_idle == "poll" else None
    pacer = Pacer(1.0 / RATE_HZ, spin_s=spin_s)
    n = int(seconds * RATE_HZ)
    late = np.empty(n)
    result: dict[str, Any] = {}

    def body() -> None:
        if cpu is not None:
            os.sched_setaffinity(0, {cpu})
        if rt_priority:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(rt_priority))
        for i in range(n):
            late[i] = pacer.wait()[1]
        result["overruns"] = pacer.overruns

    previous = sys.getswitchinterval()
    sys.setswitchinterval(SWITCH_INTERVAL_S)
    if hold is not None:
        hold.acquire()
    try:
        thread = threading.Thread(target=body, name="bench-bare-loop")
        thread.start()
        thread.join()
    finally:
        sys.setswitchinterval(previous)
        if hold is not None:
            hold.release()
    return late, int(result["overruns"])


def _phase(console: Any, seconds: float) -> tuple[np.ndarray, int]:
    """Lateness of the ticks of the next ``seconds`` and the overruns among them (a
    ``ConsolePort``, either mode)."""
    overruns0 = console.loop_stats()["overruns"]
    time.sleep(seconds)
    window = int(seconds * RATE_HZ)
    return console.recent_lateness_s()[-window:], console.loop_stats()["overruns"] - overruns0


def _rt_allowed() -> bool:
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(RT_PRIORITY))
    except (AttributeError, OSError):
        return False
    os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    return True


def _server_phases(
    prefix: str, rt_priority: int, mode: str, variant: str = "binary"
) -> list[tuple[str, object]]:
    """Idle and loaded phases of one server; ``mode`` is a key of ``_MODE_SETTINGS``,
    ``variant`` of ``_VARIANTS``."""
    import uvicorn

    from server.app import create_app
    from server.commands.serve import WS_MAX_SIZE_BYTES, WS_PER_MESSAGE_DEFLATE

    if mode not in _MODE_SETTINGS:
        raise ValueError(f"unknown mode {mode!r}; use one of {sorted(_MODE_SETTINGS)}")
    mode_prefix, mode_settings = _MODE_SETTINGS[mode]
    variant_prefix, push, fmt = _VARIANTS[variant]
    prefix = f"{prefix}{mode_prefix}{variant_prefix}"
    out: list[tuple[str, object]] = []
    port, viser_port = free_port(), free_port()
    with tempfile.TemporaryDirectory() as tmp:
        settings = Settings(
            port=port,
            viser_port=viser_port,
            data_dir=Path(tmp),
            rate_hz=RATE_HZ,
            loop_rt_priority=rt_priority,
            ws_push_on_command=push,
            # 50 clients and the probe from one address: above the per-peer default (16).
            ws_connections_per_peer=128,
            ws_connections_total=256,
            **mode_settings,
        )
        app = create_app(settings)
        server = uvicorn.Server(
            uvicorn.Config(
                app,
                host="127.0.0.1",
                port=port,
                log_level="warning",
                ws_max_size=WS_MAX_SIZE_BYTES,
                # legacy: as myohand serve was before issue 14 (deflate on, uvicorn's default)
                ws_per_message_deflate=WS_PER_MESSAGE_DEFLATE if push else True,
            )
        )
        thread = threading.Thread(target=server.run, name="bench-uvicorn", daemon=True)
        thread.start()
        while not server.started:
            if not thread.is_alive():
                raise RuntimeError(f"the {mode} server did not start: {app.state.startup_error}")
            time.sleep(0.05)
        try:
            console = app.state.ctx.console
            time.sleep(1.0)  # warm-up
            late, overruns = _phase(console, PHASE_S)
            out += [
                (f"{prefix}idle_lateness_p99_ms", _p(late, 99) * 1e3),
                (f"{prefix}idle_overruns", overruns),
            ]
            for n_clients in N_CLIENTS:
                name = f"{prefix}clients{n_clients}_"
                out += _loaded_phase(console, name, n_clients, port, viser_port, fmt, app.state.ctx)
        finally:
            server.should_exit = True
            thread.join(15)
    return out


def _loaded_phase(
    console: Any,
    name: str,
    n_clients: int,
    port: int,
    viser_port: int,
    fmt: str = "binary",
    ctx: Any = None,
) -> list[tuple[str, object]]:
    """``n_clients`` websocket clients and a viser client in another process, one phase."""
    client = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "bench.loop",
            "--clients",
            str(n_clients),
            "--port",
            str(port),
            "--viser-port",
            str(viser_port),
            "--seconds",
            str(PHASE_S + 2.5),
            "--format",
            fmt,
        ],
        stdout=subprocess.PIPE,
        text=True,
    )
    hub = ctx.services.get("telemetry") if ctx is not None else None
    # Clients connected and streaming (a loaded machine may take seconds to start them).
    deadline = time.monotonic() + 30.0
    while hub is not None and hub.client_count < n_clients and time.monotonic() < deadline:
        time.sleep(0.1)
    time.sleep(1.0 if hub is not None else 2.0)
    cpu0 = time.process_time()
    trips0 = console.safety().get("watchdog_trips", 0)
    late, overruns = _phase(console, PHASE_S)
    watchdog_trips = console.safety().get("watchdog_trips", 0) - trips0
    server_cpu = (time.process_time() - cpu0) / PHASE_S
    children0 = resource.getrusage(resource.RUSAGE_CHILDREN)
    stdout, _ = client.communicate(timeout=60)
    # The budget's windows hold the phase's last values (read once the clients are done).
    budget = hub.latency() if hub is not None else {"stages": []}
    children1 = resource.getrusage(resource.RUSAGE_CHILDREN)
    client_cpu = (
        children1.ru_utime + children1.ru_stime - children0.ru_utime - children0.ru_stime
    ) / (PHASE_S + 2.5)
    report = json.loads(stdout.strip().splitlines()[-1])
    p99 = _p(late, 99) * 1e3
    latency = np.array(report["latency_ms"])
    return [
        (f"{name}lateness_p50_ms", _p(late, 50) * 1e3),
        (f"{name}lateness_p99_ms", p99),
        (f"{name}lateness_max_ms", float(late.max()) * 1e3),
        (f"{name}overruns", overruns),
        (f"{name}watchdog_trips", watchdog_trips),
        (f"{name}samples_per_client_per_s", report["samples_per_client_per_s"]),
        (f"{name}gaps", report["gaps"]),
        (f"{name}server_cpu_cores", server_cpu),
        (f"{name}client_process_cpu_cores", client_cpu),
        (f"{name}dropped", report["dropped"]),
        (f"{name}viser_messages", report["viser_messages"]),
        (f"{name}emg_to_frame_p50_ms", _p(latency, 50)),
        (f"{name}emg_to_frame_p95_ms", _p(latency, 95)),
        (f"{name}emg_to_frame_probes", int(latency.size)),
        *_budget_figures(name, budget),
    ]


def _budget_figures(name: str, budget: dict[str, Any]) -> list[tuple[str, object]]:
    """The server's latency budget after a phase: p50/p95 per stage (ms), the p50 sum."""
    out: list[tuple[str, object]] = []
    for stage in budget.get("stages", []):
        for q in ("p50", "p95"):
            out.append((f"{name}latency_{stage['stage']}_{q}_ms", float(stage[f"{q}_ms"])))
    out.append((f"{name}latency_total_p50_ms", float(budget.get("total_p50_ms", float("nan")))))
    return out


def _bare_figures(name: str, late: np.ndarray, overruns: int) -> list[tuple[str, object]]:
    return [
        (f"{name}_lateness_p50_ms", _p(late, 50) * 1e3),
        (f"{name}_lateness_p99_ms", _p(late, 99) * 1e3),
        (f"{name}_lateness_max_ms", float(late.max()) * 1e3),
        (f"{name}_overruns", overruns),
    ]


def run() -> list[tuple[str, object]]:
    """Every figure; per priority, the bare loop runs before and after the servers, and the
    lower of its two p99 latenesses is the baseline of the ratios (a disturbance of the
    machine during one bare run cannot flatter the console)."""
    out: list[tuple[str, object]] = []
    rt = [("rt_", RT_PRIORITY)] if RUN_RT != "0" and _rt_allowed() else []
    priorities = rt if RUN_RT == "only" else [("", 0), *rt]
    for prefix, priority in priorities:
        late, overruns = bare_loop(PHASE_S, priority)
        out += _bare_figures(f"{prefix}bare", late, overruns)
        block: list[tuple[str, object]] = []
        for mode in MODES:
            for variant in VARIANTS if mode == "process" else ("binary",):
                block += _server_phases(prefix, priority, mode, variant)
        out += block
        late_after, overruns_after = bare_loop(PHASE_S, priority)
        out += _bare_figures(f"{prefix}bare_after", late_after, overruns_after)
        baseline_ms = min(_p(late, 99), _p(late_after, 99)) * 1e3
        out.append((f"{prefix}bare_baseline_p99_ms", baseline_ms))
        out += [
            (name.replace("lateness_p99_ms", "p99_over_bare"), float(value) / baseline_ms)
            for name, value in block
            if "clients" in name and name.endswith("lateness_p99_ms") and isinstance(value, float)
        ]
        out += _over_legacy(prefix, dict(block))
    return out


def _over_legacy(prefix: str, figures: dict[str, object]) -> list[tuple[str, object]]:
    """EMG command -> frame of each process variant over the legacy one (same run)."""
    out: list[tuple[str, object]] = []
    for n_clients in N_CLIENTS:
        for q in ("p50", "p95"):
            base = figures.get(f"{prefix}process_legacy_clients{n_clients}_emg_to_frame_{q}_ms")
            if not isinstance(base, float) or not base > 0:
                continue
            for variant in VARIANTS:
                if variant == "legacy":
                    continue
                vp = _VARIANTS[variant][0]
                key = f"{prefix}process_{vp}clients{n_clients}_emg_to_frame_{q}_ms"
                value = figures.get(key)
                if isinstance(value, float):
                    out.append((key.replace(f"{q}_ms", f"{q}_over_legacy"), value / base))
    return out


# ---------------------------------------------------------------------- client process
def _decoder(fmt: str) -> Any:
    """``decode(message) -> frame dict or None`` for the client's format (JSON or binary)."""
    import struct

    header = struct.Struct("<4sIqqII")
    layout: dict[str, list[str]] = {"columns": []}

    def decode(message: str | bytes) -> dict[str, Any] | None:
        if isinstance(message, bytes):
            _magic, n_cols, seq0, dropped, n, k = header.unpack_from(message)
            block = np.frombuffer(message, "<f8", offset=header.size).reshape(n_cols, n)
            frame: dict[str, Any] = dict(zip(layout["columns"], block, strict=True))
            frame.update(type="samples", seq0=seq0, dropped=dropped, n=n, decimate=k)
            return frame
        frame = json.loads(message)
        if frame.get("type") == "layout":
            layout["columns"] = frame["columns"]
        return frame if isinstance(frame, dict) else None

    return decode


async def _clients(
    n: int, port: int, viser_port: int, seconds: float, fmt: str = "json"
) -> dict[str, Any]:
    import viser
    from websockets.asyncio.client import connect
    from websockets.typing import Subprotocol

    url = f"ws://127.0.0.1:{port}/ws/telemetry"
    if fmt == "binary":
        url += "?format=binary"
    samples = [0] * n
    stats = {"gaps": 0, "dropped": 0, "viser": 0}
    latency_ms: list[float] = []
    pending: dict[str, Any] = {"target": None, "sent": 0.0}
    stop_at = time.monotonic() + seconds

    def now_ms() -> float:
        return time.perf_counter() * 1e3

    async def telemetry(i: int) -> None:
        decode = _decoder(fmt)
        async with connect(url, max_size=2**24) as ws:
            last_end: int | None = None
            report: list[list[float]] = []
            clock: list[float] = []  # [t0, t3] of the newest answer
            next_report = time.monotonic() + 0.25
            if i == 0:  # the page's part of the budget: a clock exchange to start with
                await ws.send(json.dumps({"type": "clock", "t0": now_ms()}))
            while time.monotonic() < stop_at:
                try:
                    message = await asyncio.wait_for(ws.recv(), 1.0)
                except TimeoutError:
                    continue
                rx = now_ms()
                frame = decode(message)
                if frame is None:
                    continue
                if frame["type"] == "clock":
                    clock = [frame["t0"], rx]
                    continue
                if frame["type"] != "samples":
                    continue
                if i == 0:
                    k = frame.get("decimate", 1)
                    report.append([frame["seq0"] + (frame["n"] - 1) * k, rx, now_ms()])
                    if time.monotonic() >= next_report:
                        next_report = time.monotonic() + 0.25
                        msg = {"type": "latency", "clock": clock or None, "frames": report[-32:]}
                        await ws.send(json.dumps(msg))
                        await ws.send(json.dumps({"type": "clock", "t0": now_ms()}))
                        report, clock = [], []
                if last_end is not None and frame["seq0"] != last_end + frame["dropped"]:
                    stats["gaps"] += 1
                last_end = frame["seq0"] + frame["n"]
                samples[i] += frame["n"]
                stats["dropped"] += frame["dropped"]
                target = pending["target"]
                if (
                    i == 0
                    and target is not None
                    and np.any(np.abs(np.asarray(frame["alpha_nmm"]) - target) < 1e-6)
                ):
                    latency_ms.append((time.perf_counter() - pending["sent"]) * 1e3)
                    pending["target"] = None

    async def probe() -> None:
        async with connect(url) as ws:
            await asyncio.sleep(1.0)
            level = 0.2
            while time.monotonic() < stop_at - 0.5:
                level = 0.8 if level == 0.2 else 0.2
                pending["target"] = -50.0 * level - 100.0
                pending["sent"] = time.perf_counter()
                await ws.send(json.dumps({"type": "emg", "level": level}))
                await asyncio.sleep(0.15)

    async def viser_client() -> None:
        sub = Subprotocol(f"viser-v{viser.__version__}")
        async with connect(
            f"ws://127.0.0.1:{viser_port}",
            subprotocols=[sub],
            max_size=2**24,
        ) as ws:
            while time.monotonic() < stop_at:
                try:
                    await asyncio.wait_for(ws.recv(), 1.0)
                    stats["viser"] += 1
                except TimeoutError:
                    continue

    measured_s = seconds
    await asyncio.gather(*(telemetry(i) for i in range(n)), probe(), viser_client())
    return {
        "samples_per_client_per_s": float(np.mean(samples) / measured_s),
        "gaps": stats["gaps"],
        "dropped": stats["dropped"],
        "viser_messages": stats["viser"],
        "latency_ms": latency_ms,
    }


def _client_main() -> int:
    parser = argparse.ArgumentParser(prog="python -m bench.loop")
    parser.add_argument("--clients", type=int, required=True)
    parser.add_argument("--port", type=int, required=True)
    parser.add_argument("--viser-port", type=int, required=True)
    parser.add_argument("--seconds", type=float, required=True)
    parser.add_argument("--format", choices=("json", "binary"), default="json")
    args = parser.parse_args()
    result = asyncio.run(
        _clients(args.clients, args.port, args.viser_port, args.seconds, args.format)
    )
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    sys.exit(_client_main())
