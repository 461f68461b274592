"""Soak test (``make soak``): many telemetry clients, a realtime trial and fast trials at once.

``python -m bench.soak [--seconds 60] [--clients 50]``:

1. baselines, the loop's own pacer doing nothing (``bench.loop.bare_loop``, on the loop's
   CPU, at the loop's priority, that CPU kept out of its idle states as the server keeps it,
   ``--cpu-idle``): ``bare``, half of ``--bare-s`` before the server starts and half after it
   has stopped, pooled, the other CPUs quiet; ``bare_busy``, half of ``--bare-s`` more with a
   spinning process on every other CPU (reference); and ``concurrent_bare``, a bare pacer in a
   process of its own on the loop's CPU *while the load runs*, over the same stretch as the
   loop's figures (:data:`CONCURRENT_PACER`) — the baseline the load is judged by (below);
2. ``myohand serve`` as a subprocess on free loopback ports with a temporary data directory;
3. for ``--warmup-s`` (:data:`WARMUP_S`, not measured) and then ``--seconds`` s: ``--clients``
   websocket clients reading ``/ws/telemetry`` at full rate, one realtime trial
   (``POST /api/trials``, ``pace: realtime``) lasting most of the run, fast trials posted one
   after another, and ``/api/health`` plus the server's RSS sampled every second;
4. one ``name: value`` line per figure: loop overruns and lateness p99 against the bare
   baseline, RSS of the server and of the loop process at the start of the load (after
   ``--warmup-s``) and at the end with the slope of a straight-line fit, how many clients
   received contiguous samples, samples lost, the realtime trial's rows against the ticks it
   spanned, fast trials completed.

Loopback only; bounded in time (every wait has a timeout); the server is always stopped.
Exit code 0 when the load held (no lost samples for any client, loop overruns not more
frequent than ``concurrent_bare``'s beyond the machine's noise (:func:`overruns_p_value` at
least :data:`OVERRUNS_ALPHA`), no safety trip, the realtime trial done, fast trials completed,
the RSS of the server and the loop process together growing by no more than
:data:`RSS_SLOPE_LIMIT` MiB/min under the load, from ``--warmup-s`` until the realtime trial
ends; the step its end leaves is reported on its own), 1 otherwise.

Why a concurrent baseline: on a virtual machine the host delays the loop's vCPU in bursts
that come and go over seconds to minutes (here the bare loop alone missed 0 to 88 deadlines
in 20 s between runs a few minutes apart), so a bare loop measured before and after the load
is not the machine's baseline during it. A bare pacer on the same CPU at the same time meets
the same host, the same kernel and the same load on the other CPUs; what the loop misses
beyond it is what the console's own software adds. The before-and-after comparison is
printed too (``loop_overruns_vs_bare_p_value``), with the hypervisor's ``steal`` time on the
loop's CPU for every phase (``*loop_cpu_steal_s``) and the overruns it does not account for
(:func:`overruns_beyond_steal`).

The server runs with its defaults (the loop in its own process on a CPU of its own). The
clients run in this process, kept off the loop's CPU as the lab PC's other programs should be
(README, "Timing on a lab PC"); ``--clients-anywhere`` lets them share it. On a kernel that
does not preempt system calls (``preempt=none``, this machine's), a client's system call on the
loop's CPU delays the loop's wake-up by milliseconds at times (docs/RELIABILITY.md §3).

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
from bench.loop import CPU_IDLE
from controller.runtime.process import set_threads_affinity
from server.settings import Settings

SAMPLES_HEAD = re.compile(r'^\{"type":"samples","dropped":(\d+),"seq0":(\d+),"n":(\d+)')
"""Start of a ``samples`` frame as ``server.ws`` writes it (parsed without the columns)."""

DEFAULT_RT_PRIORITY = int(Settings.model_fields["loop_rt_priority"].default)
"""The server's default ``loop_rt_priority``."""

OVERRUNS_ALPHA = 0.01
"""The load "overruns beyond the bare baseline" when :func:`overruns_p_value` is below this."""

WARMUP_S = 60.0
"""The load runs this long before it is measured: the server's memory settles in its first
minute under this load (1.4 MiB/min then, 0.03-0.25 MiB/min over the next 14 min: a 15-min
soak, docs/RELIABILITY.md §3), and a slope fitted over a minute that includes it is not
"growth"."""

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


def write_series(path: Path, health: Sequence[Sample]) -> None:
    """The per-second samples as CSV: time, ticks, overruns, lateness, RSS, trips."""
    with open(path, "w") as f:
        f.write("t_s,ticks,overruns,lateness_p99_ms,lateness_max_ms,rss_mib,loop_rss_mib,trips\n")
        for h in health:
            f.write(
                f"{h.t_s:.3f},{h.ticks},{h.overruns},{h.lateness_p99_ms:.4f},"
                f"{h.lateness_max_ms:.4f},{h.rss_mib:.2f},{h.loop_rss_mib:.2f},{h.trips}\n"
            )


def cpu_times() -> dict[int, tuple[float, float, float]]:
    """Per CPU, ``(busy_s, steal_s, total_s)`` since boot from ``/proc/stat`` (empty where
    there is none). ``steal``: time the hypervisor ran something else while this virtual CPU
    wanted to run; ``busy``: neither idle, I/O wait nor steal."""
    hz = float(os.sysconf("SC_CLK_TCK")) if hasattr(os, "sysconf") else 100.0
    out: dict[int, tuple[float, float, float]] = {}
    try:
        with open("/proc/stat") as f:
            for line in f:
                if not (line.startswith("cpu") and line[3:4].isdigit()):
                    continue
                name, *fields = line.split()
                v = [int(x) for x in fields[:8]] + [0] * (8 - len(fields[:8]))
                # user nice system idle iowait irq softirq steal
                idle, steal, total = v[3] + v[4], v[7], sum(v[:8])
                out[int(name[3:])] = ((total - idle - steal) / hz, steal / hz, total / hz)
    except OSError:
        pass
    return out


def cpu_window(
    a: dict[int, tuple[float, float, float]],
    b: dict[int, tuple[float, float, float]],
    loop_cpu: int | None,
) -> tuple[float, float]:
    """Between two :func:`cpu_times`: ``(steal on the loop's CPU, s; busy share of the other
    CPUs, 0..1)`` (NaN where unknown)."""
    steal = math.nan
    if loop_cpu is not None and loop_cpu in a and loop_cpu in b:
        steal = b[loop_cpu][1] - a[loop_cpu][1]
    others = [c for c in a if c in b and c != loop_cpu]
    total = sum(b[c][2] - a[c][2] for c in others)
    busy = sum(b[c][0] - a[c][0] for c in others)
    return steal, (busy / total if total > 0 else math.nan)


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
    cpu: dict[int, tuple[float, float, float]] = field(default_factory=dict)
    """:func:`cpu_times` when the sample was taken."""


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
                        cpu_times(),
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


CONCURRENT_PACER = """
import json, sys, time
import numpy as np
from bench.loop import bare_loop
delay_s, seconds, priority = float(sys.argv[1]), float(sys.argv[2]), int(sys.argv[3])
time.sleep(delay_s)
late, overruns = bare_loop(seconds, priority, sys.argv[4], spin_s=0.0)
p99, worst = float(np.percentile(late, 99)) * 1e3, float(late.max()) * 1e3
print(json.dumps({"seconds": seconds, "overruns": overruns, "p99_ms": p99, "max_ms": worst}))
"""
"""A bare pacer in its own process on the loop's CPU, at the loop's priority, while the load
runs (``python -c CONCURRENT_PACER DELAY SECONDS PRIORITY CPU_IDLE``): it sleeps rather than
spins before each deadline (``spin_s=0``), so that it holds the loop up by no more than its own
few microseconds a tick; prints one JSON line."""


def start_concurrent_pacer(
    delay_s: float, seconds: float, rt_priority: int, cpu_idle: str
) -> subprocess.Popen[str]:
    """:data:`CONCURRENT_PACER` as a subprocess (its output read by :func:`read_pacer`)."""
    args = [str(delay_s), str(seconds), str(rt_priority), cpu_idle]
    return subprocess.Popen(
        [sys.executable, "-c", CONCURRENT_PACER, *args], cwd=ROOT, stdout=subprocess.PIPE, text=True
    )


def read_pacer(proc: subprocess.Popen[str], timeout_s: float) -> dict[str, Any]:
    """The concurrent pacer's figures (empty if it failed)."""
    try:
        out, _ = proc.communicate(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.communicate()
        return {}
    try:
        result: dict[str, Any] = json.loads(out.strip().splitlines()[-1])
    except (ValueError, IndexError):
        return {}
    return result


def start_server(
    data_dir: Path, rt_priority: int, cpu_idle: str = CPU_IDLE
) -> tuple[subprocess.Popen[bytes], str, Path]:
    """``myohand serve`` with its defaults (3D view on), the loop at ``rt_priority`` and
    ``loop_cpu_idle=cpu_idle``."""
    log_path = data_dir / "serve.log"
    env = {
        **os.environ,
        "MYOHAND_LOOP_RT_PRIORITY": str(rt_priority),
        "MYOHAND_LOOP_CPU_IDLE": cpu_idle,
    }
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
    clients_off_loop_cpu: bool = True,
    cpu_idle: str = CPU_IDLE,
    series_csv: Path | None = None,
) -> list[tuple[str, Any]]:
    """Run the soak; returns ``(name, value)`` figures in print order.

    ``rt_priority``: SCHED_FIFO priority of the server's loop and of the bare baseline (0 or
    refused by the OS: both at normal priority). ``clients_off_loop_cpu``: the clients (this
    process) keep off the loop's CPU, as the server does (``False``: anywhere).
    ``cpu_idle``: ``loop_cpu_idle`` of the server, and of the bare loop's CPU.
    ``series_csv``: where to write the per-second samples of ``/api/health`` and the RSS.
    """
    from bench.loop import _rt_allowed, bare_loop
    from controller.runtime.process import plan_loop_cpu

    if rt_priority and not _rt_allowed():
        rt_priority = 0  # the server's loop would be refused it too
    loop_cpu, _ = plan_loop_cpu("auto")

    def bare(phase_s: float) -> tuple[np.ndarray, int, float, float]:
        a = cpu_times()
        late, overruns = bare_loop(phase_s, rt_priority, cpu_idle)
        return late, overruns, *cpu_window(a, cpu_times(), loop_cpu)

    # The bare loop runs half before the load and half after it, and the two are pooled: the
    # machine's own disturbances come and go, and one quiet stretch is not its baseline.
    before_s, before_overruns, before_steal, before_busy = bare(bare_s / 2.0)
    figures: list[tuple[str, Any]] = [
        ("seconds", seconds),
        ("clients", n_clients),
        ("rt_priority", rt_priority),
        ("cpu_idle", cpu_idle),
        ("loop_cpu", loop_cpu),
        ("clients_off_loop_cpu", clients_off_loop_cpu),
        ("bare_seconds", bare_s),
    ]
    total_s = warmup_s + seconds  # the load runs through the warm-up; figures after it
    trial_s = max(2.0, total_s - 6.0)
    with tempfile.TemporaryDirectory(prefix="myohand-soak-") as tmp:
        proc, base, log_path = start_server(Path(tmp), rt_priority, cpu_idle)
        if clients_off_loop_cpu and loop_cpu is not None:
            set_threads_affinity(_ALL_CPUS - {loop_cpu})
        try:
            ws_url = base.replace("http://", "ws://") + "/ws/telemetry"
            # The pacer measures the same stretch as the loop's figures (after the warm-up).
            pacer = start_concurrent_pacer(warmup_s, max(1.0, seconds - 1.0), rt_priority, cpu_idle)
            try:
                load = asyncio.run(run_load(base, ws_url, proc.pid, total_s, n_clients, trial_s))
            finally:
                concurrent = read_pacer(pacer, total_s + 30.0)
            if series_csv is not None:
                write_series(series_csv, load.health)
            alive = proc.poll() is None
        finally:
            stop_server(proc)
            if clients_off_loop_cpu:
                set_threads_affinity(_ALL_CPUS)
        log_tail = log_path.read_text(errors="replace").strip().splitlines()[-3:]
    after_s, after_overruns, after_steal, after_busy = bare(bare_s / 2.0)
    a = cpu_times()
    busy_s, busy_overruns = _bare_with_other_cpus_busy(
        bare_s / 2.0, rt_priority, cpu_idle, loop_cpu
    )
    busy_steal, busy_busy = cpu_window(a, cpu_times(), loop_cpu)
    bare_late_s = np.concatenate([before_s, after_s])
    bare_overruns = before_overruns + after_overruns
    bare_steal = before_steal + after_steal
    bare_beyond = overruns_beyond_steal(bare_overruns, bare_steal)
    figures += [
        ("bare_overruns_before", before_overruns),
        ("bare_overruns_after", after_overruns),
        ("bare_overruns", bare_overruns),
        ("bare_overruns_per_s", bare_overruns / bare_s),
        ("bare_lateness_p99_ms", float(np.percentile(bare_late_s, 99)) * 1e3),
        ("bare_lateness_max_ms", float(bare_late_s.max()) * 1e3),
        ("bare_loop_cpu_steal_s", bare_steal),
        ("bare_overruns_beyond_steal", bare_beyond),
        ("bare_other_cpus_busy", (before_busy + after_busy) / 2.0),
        ("bare_busy_seconds", bare_s / 2.0),
        ("bare_busy_overruns", busy_overruns),
        ("bare_busy_overruns_per_s", busy_overruns / (bare_s / 2.0)),
        ("bare_busy_lateness_p99_ms", float(np.percentile(busy_s, 99)) * 1e3),
        ("bare_busy_lateness_max_ms", float(busy_s.max()) * 1e3),
        ("bare_busy_loop_cpu_steal_s", busy_steal),
        ("bare_busy_other_cpus_busy", busy_busy),
    ]
    health = [h for h in load.health if h.t_s >= warmup_s] or load.health
    if len(health) >= 2:
        first, last = health[0], health[-1]
        span_s = last.t_s - first.t_s
        load_overruns = last.overruns - first.overruns
        load_steal, load_busy = cpu_window(first.cpu, last.cpu, loop_cpu)
        load_beyond = overruns_beyond_steal(load_overruns, load_steal)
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
            ("loop_overruns", load_overruns),
            ("loop_overruns_per_s", load_overruns / span_s if span_s > 0 else math.nan),
            (
                "loop_overruns_vs_bare_p_value",
                overruns_p_value(bare_overruns, bare_s, load_overruns, span_s),
            ),
            (
                "loop_overruns_vs_bare_busy_p_value",
                overruns_p_value(busy_overruns, bare_s / 2.0, load_overruns, span_s),
            ),
            ("loop_cpu_steal_s", load_steal),
            ("other_cpus_busy", load_busy),
            ("loop_overruns_beyond_steal", load_beyond),
            (
                "loop_overruns_beyond_steal_vs_bare_p_value",
                overruns_p_value(bare_beyond, bare_s, load_beyond, span_s),
            ),
            ("concurrent_bare_seconds", concurrent.get("seconds", math.nan)),
            ("concurrent_bare_overruns", concurrent.get("overruns", math.nan)),
            (
                "concurrent_bare_overruns_per_s",
                concurrent.get("overruns", math.nan) / concurrent.get("seconds", math.nan),
            ),
            ("concurrent_bare_lateness_max_ms", concurrent.get("max_ms", math.nan)),
            (
                "loop_overruns_vs_concurrent_bare_p_value",
                overruns_p_value(
                    int(concurrent["overruns"]), float(concurrent["seconds"]), load_overruns, span_s
                )
                if concurrent
                else 0.0,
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


def _bare_with_other_cpus_busy(
    seconds: float, rt_priority: int, cpu_idle: str, loop_cpu: int | None
) -> tuple[np.ndarray, int]:
    """The bare loop on the loop's CPU while a process doing nothing but spin runs on every
    other CPU: a reference for what the machine alone does to a loop whose own CPU is free
    while the others are busy (on a virtual machine the host runs a vCPU less promptly while
    the others run: ``steal``).
    """
    from bench.loop import bare_loop

    others = sorted(_ALL_CPUS - {loop_cpu})
    hogs = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in others]
    try:
        for hog, other in zip(hogs, others, strict=True):
            os.sched_setaffinity(hog.pid, {other})
        return bare_loop(seconds, rt_priority, cpu_idle)
    finally:
        for hog in hogs:
            hog.kill()
            hog.wait(5.0)


def overruns_beyond_steal(overruns: int, steal_s: float, rate_hz: float = 1000.0) -> int:
    """The overruns that the hypervisor's steal on the loop's CPU does not account for.

    While the host runs something else on the loop's virtual CPU, nothing in the guest runs:
    ``d`` seconds taken at once make the loop miss about ``d * rate_hz`` deadlines. So at most
    ``steal_s * rate_hz`` of a window's overruns are the host's; the rest happened inside the
    machine the software controls. (Generous to the load where steal comes in slices shorter
    than a period; ``/proc/stat`` counts it in 10 ms units. Unknown steal (NaN, no
    ``/proc/stat``): nothing is discounted.)
    """
    if not math.isfinite(steal_s):
        return int(overruns)
    return max(0, int(overruns) - round(steal_s * rate_hz))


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
        and f.get("loop_overruns_vs_concurrent_bare_p_value", 0.0) >= OVERRUNS_ALPHA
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
    parser.add_argument(
        "--seconds", type=float, default=60.0, help="load measured after the warm-up, s (60)"
    )
    parser.add_argument("--clients", type=int, default=50, help="telemetry clients (50)")
    parser.add_argument(
        "--bare-s", type=float, default=20.0, help="bare-loop baseline, half before and after (20)"
    )
    parser.add_argument(
        "--warmup-s",
        type=float,
        default=WARMUP_S,
        help=f"the same load first, not measured, s ({WARMUP_S:g})",
    )
    parser.add_argument(
        "--rt-priority",
        type=int,
        default=int(os.environ.get("MYOHAND_LOOP_RT_PRIORITY", DEFAULT_RT_PRIORITY)),
        help="SCHED_FIFO priority of the loop and the bare baseline, 0 = normal "
        f"(default: MYOHAND_LOOP_RT_PRIORITY, else {DEFAULT_RT_PRIORITY}, the server's default)",
    )
    parser.add_argument(
        "--cpu-idle",
        choices=("poll", "os"),
        default=CPU_IDLE,
        help="loop_cpu_idle of the server and the bare loop's CPU "
        f"(default {CPU_IDLE}: MYOHAND_LOOP_CPU_IDLE, else the server's default)",
    )
    parser.add_argument(
        "--series-csv",
        type=Path,
        default=None,
        help="write the per-second health and RSS samples to this CSV file",
    )
    parser.add_argument(
        "--clients-anywhere",
        action="store_true",
        help="let the clients (this process) share the loop's CPU (default: kept off it, "
        "like the server)",
    )
    args = parser.parse_args(argv)
    if not (args.seconds > 0 and args.clients >= 1 and args.bare_s > 0 and args.warmup_s >= 0):
        parser.error("--seconds and --bare-s must be > 0, --clients >= 1, --warmup-s >= 0")
    series_csv = args.series_csv.resolve() if args.series_csv is not None else None
    os.chdir(ROOT)
    figures = soak(
        args.seconds,
        args.clients,
        args.bare_s,
        args.warmup_s,
        args.rt_priority,
        not args.clients_anywhere,
        args.cpu_idle,
        series_csv,
    )
    for name, value in figures:
        text = f"{value:.6g}" if isinstance(value, float) else str(value)
        print(f"soak.{name}: {text}", flush=True)
    ok = held(figures)
    print(f"soak.held: {ok}", flush=True)
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
