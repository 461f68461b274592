"""Soak test (``make soak``): many telemetry clients, a realtime trial and fast trials at once.

``python -m bench.soak [--seconds 60] [--clients 50]``:

1. ``bare``: the loop's own pacer doing nothing (``bench.loop.bare_loop``, on the loop's CPU,
   at the loop's priority) for half of ``--bare-s`` before the server starts and half after
   it has stopped, pooled — the baseline of this machine in this run; and, for reference
   (``bare_busy``), half of ``--bare-s`` more with a busy loop on every other CPU;
2. ``myohand serve`` as a subprocess on free loopback ports with a temporary data directory;
3. for ``--seconds`` s: ``--clients`` websocket clients reading ``/ws/telemetry`` at full rate,
   one realtime trial (``POST /api/trials``, ``pace: realtime``) lasting most of the run, fast
   trials posted one after another, and ``/api/health`` plus the server's RSS sampled every
   second;
4. one ``name: value`` line per figure: loop overruns and lateness p99 against the bare
   baseline, RSS of the server and of the loop process at the start of the load (after
   ``--warmup-s``) and at the end with the slope of a straight-line fit, how many clients
   received contiguous samples, samples lost, the realtime trial's rows against the ticks it
   spanned, fast trials completed.

Loopback only; bounded in time (every wait has a timeout); the server is always stopped.
Exit code 0 when the load held (no lost samples for any client, loop overruns not more
frequent than the bare baseline's beyond the machine's noise (:func:`overruns_p_value` at
least :data:`OVERRUNS_ALPHA`), no safety trip, the realtime trial done, fast trials completed,
the RSS of the server and the loop process together growing by no more than
:data:`RSS_SLOPE_LIMIT` MiB/min under the load, from ``--warmup-s`` until the realtime trial
ends; the step its end leaves is reported on its own), 1 otherwise.

The server runs with its defaults (the loop in its own process on a CPU of its own); the
clients run in this process, which nothing confines: they may share the loop's CPU, as a
browser on the lab PC would.

Not named ``run``: ``python -m bench`` runs every module's ``run()``, and this one is long.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import math
import os
import re
import signal
import subprocess
import sys
import tempfile
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import websockets

from bench._serve import ROOT, spawn_serve
from controller.runtime.process import set_threads_affinity
from server.settings import Settings

SAMPLES_HEAD = re.compile(r'^\{"type":"samples","dropped":(\d+),"seq0":(\d+),"n":(\d+)')
"""Start of a ``samples`` frame as ``server.ws`` writes it (parsed without the columns)."""

DEFAULT_RT_PRIORITY = int(Settings.model_fields["loop_rt_priority"].default)
"""The server's default ``loop_rt_priority``."""

OVERRUNS_ALPHA = 0.01
"""The load "overruns beyond the bare baseline" when :func:`overruns_p_value` is below this."""

RSS_SLOPE_LIMIT = 1.0
"""Most memory growth the load may show (server + loop process, straight-line fit), MiB/min:
"no memory growth", allowing for the allocator's noise."""

REALTIME_STEPS = [[0.0, 0.0], [1.0, 0.6], [4.0, 0.2], [7.0, 0.8], [10.0, 0.0]]
FAST_TRIAL = {
    "duration_s": 5.0,
    "pace": "fast",
    "emg": {"kind": "steps", "steps": [[0.0, 0.0], [1.0, 0.6], [3.0, 0.2]]},
}


def rss_mib(pid: int) -> float:
    """Resident set size of ``pid``, MiB (psutil if installed, else ``/proc/PID/status``)."""
    try:
        import psutil

        return float(psutil.Process(pid).memory_info().rss) / 2**20
    except ImportError:
        pass
    with open(f"/proc/{pid}/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return float(line.split()[1]) / 1024.0
    return math.nan


def _rss_or_nan(pid: object) -> float:
    if not isinstance(pid, int):
        return math.nan
    try:
        return rss_mib(pid)
    except (OSError, ValueError):
        return math.nan


def _slope_mib_per_min(t_s: np.ndarray, rss: np.ndarray) -> float:
    """Slope of a straight-line fit, MiB/min (NaN with fewer than 3 finite points)."""
    ok = np.isfinite(rss)
    if ok.sum() < 3:
        return math.nan
    return float(np.polyfit(t_s[ok], rss[ok], 1)[0]) * 60.0


@dataclass
class ClientStats:
    """What one telemetry client saw."""

    frames: int = 0
    samples: int = 0
    gaps: int = 0
    missing: int = 0
    dropped: int = 0
    first_seq: int | None = None
    next_seq: int | None = None
    error: str | None = None

    @property
    def contiguous(self) -> bool:
        return self.error is None and self.gaps == 0 and self.dropped == 0 and self.samples > 0


@dataclass
class Sample:
    t_s: float
    ticks: int
    overruns: int
    lateness_p99_ms: float
    lateness_max_ms: float
    rss_mib: float
    loop_rss_mib: float
    """RSS of the loop's own process (NaN when the loop runs as a thread of the server)."""
    trips: int
    trip_cause: str | None


@dataclass
class Load:
    clients: list[ClientStats] = field(default_factory=list)
    health: list[Sample] = field(default_factory=list)
    realtime: dict[str, Any] = field(default_factory=dict)
    fast_done: int = 0
    fast_refused: dict[int, int] = field(default_factory=dict)
    t0: float = 0.0
    """``time.monotonic()`` at the start of the load (health samples' ``t_s`` are from it)."""


async def telemetry_client(url: str, stats: ClientStats, stop: asyncio.Event) -> None:
    """Read every frame at full rate; check that sequence numbers are contiguous."""
    try:
        async with websockets.connect(url, max_size=2**24, proxy=None) as ws:
            while not stop.is_set():
                try:
                    text = await asyncio.wait_for(ws.recv(), 1.0)
                except TimeoutError:
                    continue
                if not isinstance(text, str):
                    continue
                head = SAMPLES_HEAD.match(text)
                if head is None:
                    if text.startswith('{"type":"samples"'):
                        frame = json.loads(text)
                        dropped, seq0, n = frame["dropped"], frame["seq0"], frame["n"]
                    else:
                        continue
                else:
                    dropped, seq0, n = (int(g) for g in head.groups())
                stats.frames += 1
                stats.samples += n
                stats.dropped += dropped
                if stats.next_seq is None:
                    stats.first_seq = seq0
                elif seq0 != stats.next_seq:
                    stats.gaps += 1
                    stats.missing += max(0, seq0 - stats.next_seq)
                stats.next_seq = seq0 + n
    except Exception as exc:  # a client failure is a result, not a crash of the soak
        stats.error = repr(exc)


async def sample_health(
    base: str, pid: int, out: list[Sample], stop: asyncio.Event, t0: float
) -> None:
    async with httpx.AsyncClient(base_url=base, timeout=5.0) as http:
        while not stop.is_set():
            try:
                body = (await http.get("/api/health")).json()
                loop, safety = body["loop"], body.get("safety", {})
                child = (loop.get("process") or {}).get("pid")
                out.append(
                    Sample(
                        time.monotonic() - t0,
                        int(loop["ticks"]),
                        int(loop["overruns"]),
                        float(loop.get("lateness_p99_ms") or math.nan),
                        float(loop.get("lateness_max_ms") or math.nan),
                        rss_mib(pid),
                        _rss_or_nan(child),
                        int(safety.get("trips", 0)),
                        safety.get("cause"),
                    )
                )
            except (httpx.HTTPError, KeyError, ValueError):
                pass
            try:
                await asyncio.wait_for(stop.wait(), 1.0)
            except TimeoutError:
                pass


async def wait_trial(http: httpx.AsyncClient, trial_id: str, timeout_s: float) -> dict[str, Any]:
    deadline = time.monotonic() + timeout_s
    status: dict[str, Any] = {}
    while time.monotonic() < deadline:
        status = (await http.get(f"/api/trials/{trial_id}")).json()
        if status.get("status") not in ("queued", "running"):
            return status
        await asyncio.sleep(0.2)
    return status


async def realtime_trial(base: str, duration_s: float, out: dict[str, Any]) -> None:
    doc = {
        "duration_s": duration_s,
        "pace": "realtime",
        "emg": {"kind": "steps", "steps": [s for s in REALTIME_STEPS if s[0] < duration_s]},
    }
    async with httpx.AsyncClient(base_url=base, timeout=10.0) as http:
        r = await http.post("/api/trials", json=doc)
        out["create_status"] = r.status_code
        if r.status_code != 201:
            out["error"] = r.text[:200]
            return
        trial_id = r.json()["id"]
        status = await wait_trial(http, trial_id, duration_s + 30.0)
        out["ended_at"] = time.monotonic()
        out["status"] = status.get("status")
        samples = await http.get(f"/api/trials/{trial_id}/samples")
        rows = samples.text.strip().splitlines()[1:]
        out["rows"] = len(rows)
        out["expected_rows"] = round(duration_s * 1000.0)
        t = np.array([float(line.split(",", 1)[0]) for line in rows]) if rows else np.zeros(0)
        steps = np.diff(t)
        out["max_step_ms"] = float(steps.max() * 1e3) if steps.size else math.nan


async def fast_trials(base: str, stop: asyncio.Event, load: Load) -> None:
    async with httpx.AsyncClient(base_url=base, timeout=30.0) as http:
        while not stop.is_set():
            r = await http.post("/api/trials", json=FAST_TRIAL)
            if r.status_code != 201:
                load.fast_refused[r.status_code] = load.fast_refused.get(r.status_code, 0) + 1
                try:
                    await asyncio.wait_for(stop.wait(), 1.0)
                except TimeoutError:
                    pass
                continue
            status = await wait_trial(http, r.json()["id"], 60.0)
            if status.get("status") == "done":
                load.fast_done += 1


async def run_load(
    base: str, ws_url: str, pid: int, seconds: float, n_clients: int, trial_s: float
) -> Load:
    load = Load(clients=[ClientStats() for _ in range(n_clients)])
    stop = asyncio.Event()
    t0 = load.t0 = time.monotonic()
    tasks = [asyncio.create_task(telemetry_client(ws_url, stats, stop)) for stats in load.clients]
    tasks.append(asyncio.create_task(sample_health(base, pid, load.health, stop, t0)))
    await asyncio.sleep(1.0)  # clients connected before the trials start
    realtime = asyncio.create_task(realtime_trial(base, trial_s, load.realtime))
    tasks.append(asyncio.create_task(fast_trials(base, stop, load)))
    await asyncio.sleep(max(0.0, seconds - (time.monotonic() - t0)))
    stop.set()
    await asyncio.wait(tasks, timeout=30.0)
    await asyncio.wait_for(realtime, timeout=60.0)
    return load


def start_server(data_dir: Path, rt_priority: int) -> tuple[subprocess.Popen[bytes], str, Path]:
    """``myohand serve`` with its defaults (3D view on) and the loop at ``rt_priority``."""
    log_path = data_dir / "serve.log"
    env = {**os.environ, "MYOHAND_LOOP_RT_PRIORITY": str(rt_priority)}
    proc, base = spawn_serve(data_dir, log_path, viser=True, env=env)
    return proc, base, log_path


def stop_server(proc: subprocess.Popen[bytes]) -> None:
    if proc.poll() is not None:
        return
    proc.send_signal(signal.SIGINT)
    try:
        proc.wait(20.0)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait(5.0)


def soak(
    seconds: float,
    n_clients: int,
    bare_s: float,
    warmup_s: float,
    rt_priority: int = 0,
    clients_off_loop_cpu: bool = False,
) -> list[tuple[str, Any]]:
    """Run the soak; returns ``(name, value)`` figures in print order.

    ``rt_priority``: SCHED_FIFO priority of the server's loop and of the bare baseline (0 or
    refused by the OS: both at normal priority). ``clients_off_loop_cpu``: the clients (this
    process) keep off the loop's CPU, as the server does (default: anywhere, like a browser).
    """
    from bench.loop import _rt_allowed, bare_loop

    if rt_priority and not _rt_allowed():
        rt_priority = 0  # the server's loop would be refused it too
    # The bare loop runs half before the load and half after it, and the two are pooled: the
    # machine's own disturbances come and go, and one quiet stretch is not its baseline.
    before_s, before_overruns = bare_loop(bare_s / 2.0, rt_priority)
    figures: list[tuple[str, Any]] = [
        ("seconds", seconds),
        ("clients", n_clients),
        ("rt_priority", rt_priority),
        ("clients_off_loop_cpu", clients_off_loop_cpu),
        ("bare_seconds", bare_s),
    ]
    trial_s = max(2.0, seconds - 6.0)
    with tempfile.TemporaryDirectory(prefix="myohand-soak-") as tmp:
        proc, base, log_path = start_server(Path(tmp), rt_priority)
        if clients_off_loop_cpu:
            _keep_off_loop_cpu()
        try:
            ws_url = base.replace("http://", "ws://") + "/ws/telemetry"
            load = asyncio.run(run_load(base, ws_url, proc.pid, seconds, n_clients, trial_s))
            alive = proc.poll() is None
        finally:
            stop_server(proc)
            if clients_off_loop_cpu:
                set_threads_affinity(_ALL_CPUS)
        log_tail = log_path.read_text(errors="replace").strip().splitlines()[-3:]
    after_s, after_overruns = bare_loop(bare_s / 2.0, rt_priority)
    busy_s, busy_overruns = _bare_with_other_cpus_busy(bare_s / 2.0, rt_priority)
    bare_late_s = np.concatenate([before_s, after_s])
    bare_overruns = before_overruns + after_overruns
    figures += [
        ("bare_overruns_before", before_overruns),
        ("bare_overruns_after", after_overruns),
        ("bare_overruns", bare_overruns),
        ("bare_overruns_per_s", bare_overruns / bare_s),
        ("bare_lateness_p99_ms", float(np.percentile(bare_late_s, 99)) * 1e3),
        ("bare_lateness_max_ms", float(bare_late_s.max()) * 1e3),
        ("bare_busy_seconds", bare_s / 2.0),
        ("bare_busy_overruns", busy_overruns),
        ("bare_busy_overruns_per_s", busy_overruns / (bare_s / 2.0)),
        ("bare_busy_lateness_p99_ms", float(np.percentile(busy_s, 99)) * 1e3),
    ]
    health = [h for h in load.health if h.t_s >= warmup_s] or load.health
    if len(health) >= 2:
        first, last = health[0], health[-1]
        span_s = last.t_s - first.t_s
        t = np.array([h.t_s for h in health])
        rss = np.array([h.rss_mib for h in health])
        loop_rss = np.array([h.loop_rss_mib for h in health])
        total = rss + np.where(np.isfinite(loop_rss), loop_rss, 0.0)
        slope = _slope_mib_per_min(t, total)
        # Under load the memory must stay flat. The realtime trial's end (its metrics, then
        # the soak downloading all its samples) needs a few MiB for a moment, which the
        # allocator keeps: a one-time step, reported on its own, not a slope.
        ended = load.realtime.get("ended_at")
        end_t = (float(ended) - load.t0 - 1.0) if ended is not None else math.inf
        steady = t <= end_t
        steady_slope = _slope_mib_per_min(t[steady], total[steady])
        after = total[~steady]
        step = float(after.max() - total[steady][-1]) if after.size and steady.any() else math.nan
        p99 = np.array([h.lateness_p99_ms for h in health])
        figures += [
            ("loop_seconds_measured", span_s),
            ("loop_ticks", last.ticks - first.ticks),
            ("loop_rate_hz", (last.ticks - first.ticks) / span_s if span_s > 0 else math.nan),
            ("loop_overruns", last.overruns - first.overruns),
            (
                "loop_overruns_per_s",
                (last.overruns - first.overruns) / span_s if span_s > 0 else math.nan,
            ),
            (
                "loop_overruns_vs_bare_p_value",
                overruns_p_value(bare_overruns, bare_s, last.overruns - first.overruns, span_s),
            ),
            (
                "loop_overruns_vs_bare_busy_p_value",
                overruns_p_value(
                    busy_overruns, bare_s / 2.0, last.overruns - first.overruns, span_s
                ),
            ),
            ("loop_lateness_p99_ms_median", float(np.nanmedian(p99))),
            ("loop_lateness_p99_ms_worst", float(np.nanmax(p99))),
            ("loop_lateness_max_ms", float(np.nanmax([h.lateness_max_ms for h in health]))),
            (
                "loop_p99_over_bare_p99",
                float(np.nanmax(p99)) / (float(np.percentile(bare_late_s, 99)) * 1e3),
            ),
            ("rss_start_mib", first.rss_mib),
            ("rss_end_mib", last.rss_mib),
            ("loop_rss_start_mib", first.loop_rss_mib),
            ("loop_rss_end_mib", last.loop_rss_mib),
            ("rss_total_growth_mib", float(total[-1] - total[0])),
            ("rss_total_slope_mib_per_min", slope),
            ("rss_under_load_seconds", float(t[steady][-1] - t[0]) if steady.any() else 0.0),
            ("rss_under_load_slope_mib_per_min", steady_slope),
            ("rss_step_at_realtime_trial_end_mib", step),
            ("safety_trips", last.trips - load.health[0].trips),
            ("safety_trip_causes", sorted({h.trip_cause for h in load.health if h.trip_cause})),
        ]
    contiguous = sum(c.contiguous for c in load.clients)
    lost = sum(c.missing + c.dropped for c in load.clients)
    errors = [c.error for c in load.clients if c.error]
    samples = [c.samples for c in load.clients]
    figures += [
        ("clients_contiguous", f"{contiguous}/{len(load.clients)}"),
        ("clients_samples_min", min(samples) if samples else 0),
        ("clients_samples_max", max(samples) if samples else 0),
        ("clients_errors", len(errors)),
        ("samples_lost", lost),
        ("realtime_trial_status", load.realtime.get("status", load.realtime.get("create_status"))),
        ("realtime_trial_rows", load.realtime.get("rows", 0)),
        ("realtime_trial_expected_rows", load.realtime.get("expected_rows", 0)),
        ("realtime_trial_max_step_ms", load.realtime.get("max_step_ms", math.nan)),
        ("fast_trials_completed", load.fast_done),
        ("fast_trials_refused", dict(load.fast_refused) or 0),
        ("server_alive_at_end", alive),
    ]
    if errors:
        figures.append(("first_client_error", errors[0][:200]))
    if not alive or errors:
        figures.append(("server_log_tail", " | ".join(log_tail)[:400]))
    return figures


_ALL_CPUS = set(os.sched_getaffinity(0))


def _keep_off_loop_cpu() -> None:
    """Every thread of this process off the CPU the loop process takes by default."""
    from controller.runtime.process import plan_loop_cpu

    cpu, isolate = plan_loop_cpu("auto")
    if cpu is not None and isolate:
        set_threads_affinity(_ALL_CPUS - {cpu})


def _bare_with_other_cpus_busy(seconds: float, rt_priority: int) -> tuple[np.ndarray, int]:
    """The bare loop on the loop's CPU while a busy loop runs on every other CPU.

    Not the baseline the soak is judged by (that is the quiet bare loop): a reference for
    what the machine alone does to a loop whose own CPU is free while the others are busy
    (on a VM the host's scheduling of one virtual CPU depends on the others).
    """
    from bench.loop import bare_loop
    from controller.runtime.process import plan_loop_cpu

    cpu, _ = plan_loop_cpu("auto")
    others = sorted(set(os.sched_getaffinity(0)) - ({cpu} if cpu is not None else set()))
    hogs = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in others]
    try:
        for hog, other in zip(hogs, others, strict=True):
            os.sched_setaffinity(hog.pid, {other})
        return bare_loop(seconds, rt_priority)
    finally:
        for hog in hogs:
            hog.kill()
            hog.wait(5.0)


def overruns_p_value(bare_n: int, bare_s: float, load_n: int, load_s: float) -> float:
    """One-sided p-value of "the loaded loop overruns more often than the bare loop".

    Both counts are rare events at some rate; with equal rates, of the ``bare_n + load_n``
    overruns a share ``load_s / (bare_s + load_s)`` falls in the loaded run (the exact
    conditional test for two Poisson rates, ``scipy.stats.binomtest``). A small p-value means
    the load made the loop overrun more; a large one, that the difference is the machine's
    noise.
    """
    from scipy.stats import binomtest

    total = bare_n + load_n
    if total == 0 or not (bare_s > 0 and load_s > 0):
        return 1.0
    share = load_s / (bare_s + load_s)
    return float(binomtest(load_n, total, share, alternative="greater").pvalue)


def held(figures: Sequence[tuple[str, Any]]) -> bool:
    """Whether the run met the issue's bar (see the module docstring)."""
    f = dict(figures)
    n = f["clients"]
    return (
        f["samples_lost"] == 0
        and f["clients_contiguous"] == f"{n}/{n}"
        and f.get("loop_overruns_vs_bare_p_value", 0.0) >= OVERRUNS_ALPHA
        and f.get("safety_trips", 1) == 0
        and f.get("rss_under_load_slope_mib_per_min", math.inf) <= RSS_SLOPE_LIMIT
        and f["realtime_trial_status"] == "done"
        and f["fast_trials_completed"] > 0
        and f["server_alive_at_end"] is True
    )


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m bench.soak", description=__doc__.split("\n")[0]
    )
    parser.add_argument("--seconds", type=float, default=60.0, help="load duration, s (60)")
    parser.add_argument("--clients", type=int, default=50, help="telemetry clients (50)")
    parser.add_argument(
        "--bare-s", type=float, default=20.0, help="bare-loop baseline, half before and after (20)"
    )
    parser.add_argument("--warmup-s", type=float, default=5.0, help="ignored at the start, s (5)")
    parser.add_argument(
        "--rt-priority",
        type=int,
        default=int(os.environ.get("MYOHAND_LOOP_RT_PRIORITY", DEFAULT_RT_PRIORITY)),
        help="SCHED_FIFO priority of the loop and the bare baseline, 0 = normal "
        f"(default: MYOHAND_LOOP_RT_PRIORITY, else {DEFAULT_RT_PRIORITY}, the server's default)",
    )
    parser.add_argument(
        "--clients-off-loop-cpu",
        action="store_true",
        help="keep the clients (this process) off the loop's CPU, like the server",
    )
    args = parser.parse_args(argv)
    if not (args.seconds > 0 and args.clients >= 1 and args.bare_s > 0 and args.warmup_s >= 0):
        parser.error("--seconds and --bare-s must be > 0, --clients >= 1, --warmup-s >= 0")
    os.chdir(ROOT)
    figures = soak(
        args.seconds,
        args.clients,
        args.bare_s,
        args.warmup_s,
        args.rt_priority,
        args.clients_off_loop_cpu,
    )
    for name, value in figures:
        text = f"{value:.6g}" if isinstance(value, float) else str(value)
        print(f"soak.{name}: {text}", flush=True)
    ok = held(figures)
    print(f"soak.held: {ok}", flush=True)
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
