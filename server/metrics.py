"""Prometheus metrics of the console, read from the live stats at scrape time.

:class:`ConsoleCollector` is a custom ``prometheus_client`` collector: each scrape calls the
same ``stats()`` functions as ``GET /api/health`` (loop, hand link, EMG source, telemetry hub,
supervisor, security), so nothing is updated from the control thread. The only state kept
here is the count of safety trips by cause, from an event-bus listener (the bus's dispatcher
thread, never the control thread). Every app gets its own ``CollectorRegistry`` (tests build
many apps; the global registry is never used).

Metric names (all prefixed ``myohand_``; ``*_total`` are counters):

- loop: ``loop_running``, ``loop_ticks_total``, ``loop_overruns_total``,
  ``loop_tick_errors_total``, ``loop_hand_faults_total``, ``loop_rate_hz``,
  ``loop_target_rate_hz``, ``loop_lateness_seconds{quantile="0.5"|"0.99"|"1"}`` (over the
  loop's recent window; ``1`` is the maximum), ``loop_tick_cost_seconds`` (mean);
- websocket: ``ws_clients``, ``ws_connections_total``, ``ws_frames_published_total``,
  ``ws_dropped_samples`` (samples dropped for the connected clients, a gauge);
- safety: ``safety_tripped``, ``safety_trips_total``, ``safety_trips_by_cause_total{cause}``,
  ``safety_torque_limited_ticks_total``, ``safety_watchdog_trips_total``, ``emg_stale``;
- devices: ``hand_link_errors_total{kind}`` (serial counters: CRC, length, timeouts, port
  errors, lost frames, bad payloads, transmit errors, reconnects), ``hand_link_up``,
  ``emg_dropouts_total``, ``emg_errors_total``;
- latency budget (``server.latency``): ``latency_seconds{stage, quantile="0.5"|"0.95"}``,
  the stages in pipeline order (``command``, ``source``, ``processing``, ``tick``,
  ``publish``, ``network``, ``draw``; NaN while a stage has no value yet);
- events: ``events_published_total``, ``events_dropped_total``;
- security: ``security_refusals_total{code}``, ``operator_lease_held``,
  ``operator_lease_takeovers_total``.
"""

from __future__ import annotations

import logging
import math
import threading
from collections import deque
from collections.abc import Callable, Iterator, Mapping
from typing import Any

from prometheus_client import CollectorRegistry
from prometheus_client.core import CounterMetricFamily, GaugeMetricFamily, Metric
from prometheus_client.registry import Collector

logger = logging.getLogger(__name__)

PREFIX = "myohand"

LINK_ERROR_KEYS = (
    "crc_errors",
    "length_errors",
    "timeouts",
    "port_errors",
    "lost_frames",
    "bad_payloads",
    "tx_errors",
    "tx_dropped",
    "reconnects",
)
"""Counters of ``SerialHand.stats()`` exported as ``hand_link_errors_total{kind}``."""

ContextSource = Callable[[], Any]
"""Returns the running ``server.deps.AppContext`` (``settings``, ``console``, ``services``)
or ``None`` while the app is not running."""


def _number(value: object) -> float | None:
    """``value`` as a finite float, else ``None`` (bools, strings and NaN are not numbers)."""
    if isinstance(value, bool) or not isinstance(value, int | float):
        return None
    out = float(value)
    return out if math.isfinite(out) else None


class TripCounter:
    """Safety trips by cause, counted from the console's event bus (dispatcher thread).

    Attached late (at the first scrape), it first counts the trips still in the bus's recent
    history; an event seen both there and by the listener is counted once.
    """

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self.by_cause: dict[str, int] = {}
        self._unsubscribe: Callable[[], None] | None = None
        self._bus: object | None = None
        # ids of counted trip events (the bus keeps them alive in its history, so ids are
        # unique while they could be delivered twice); bounded.
        self._seen: deque[int] = deque(maxlen=1024)

    @property
    def attached(self) -> bool:
        return self._bus is not None

    def attach(self, events: Any) -> None:
        """Listen to ``events`` (an ``EventBus``); re-attaching to another bus resets counts."""
        if events is self._bus:
            return
        self.detach()
        with self._lock:
            self.by_cause = {}
            self._seen.clear()
        self._unsubscribe = events.subscribe(self.on_event)
        self._bus = events
        for event in events.recent():
            self.on_event(event)

    def detach(self) -> None:
        if self._unsubscribe is not None:
            self._unsubscribe()
        self._unsubscribe = None
        self._bus = None

    def on_event(self, event: Mapping[str, Any]) -> None:
        if event.get("kind") != "trip":
            return
        cause = str(event.get("cause") or "unknown")
        with self._lock:
            if id(event) in self._seen:
                return
            self._seen.append(id(event))
            self.by_cause[cause] = self.by_cause.get(cause, 0) + 1

    def snapshot(self) -> dict[str, int]:
        with self._lock:
            return dict(self.by_cause)


class ConsoleCollector(Collector):
    """Reads the console's stats at scrape time (see the module docstring).

    Parameters
    ----------
    context : callable
        Returns the running app context or ``None`` (only ``myohand_up 0`` is exported then).
    security : callable, optional
        Returns the app's ``server.security.Security`` (or ``None``).
    trips : TripCounter, optional
        Trip counts by cause; attached to the console's event bus at the first scrape that
        finds a console (counting the trips still in the bus's history) unless
        :meth:`TripCounter.attach` was called before.
    """

    def __init__(
        self,
        context: ContextSource,
        *,
        security: Callable[[], Any] | None = None,
        trips: TripCounter | None = None,
    ) -> None:
        self._context = context
        self._security = security
        self.trips = trips if trips is not None else TripCounter()

    def describe(self) -> Iterator[Metric]:
        # The metric set depends on the devices: no fixed description (scrape-time only).
        return iter(())

    def collect(self) -> Iterator[Metric]:
        ctx = self._context()
        up = GaugeMetricFamily(f"{PREFIX}_up", "1 while the console (control loop) is built")
        up.add_metric([], 0.0 if ctx is None else 1.0)
        yield up
        if ctx is not None:
            try:
                yield from self._console_metrics(ctx)
            except Exception:
                # A scrape must never take the server down; the failure is logged.
                logger.exception("collecting console metrics failed")
        security = self._security() if self._security is not None else None
        if security is not None:
            yield from _security_metrics(security.stats())

    # ------------------------------------------------------------------ console
    def _console_metrics(self, ctx: Any) -> Iterator[Metric]:
        console = ctx.console
        if not self.trips.attached:
            self.trips.attach(console.events)
        yield from _loop_metrics(console.loop_stats())
        safety = console.safety()
        yield from _safety_metrics(safety, self.trips.snapshot())
        yield from _hand_metrics(console.hand_info())
        yield from _emg_metrics(console.emg_info())
        yield from _trust_metrics(console.trust())
        events = console.events
        yield _counter("events_published", "events published on the bus", events.published)
        yield _counter("events_dropped", "events dropped by a full bus", events.dropped)
        hub = ctx.services.get("telemetry") if getattr(ctx, "services", None) else None
        if hub is not None:
            yield from _ws_metrics(hub.stats())
            yield from _latency_metrics(hub.latency())


def _gauge(name: str, doc: str, value: object) -> GaugeMetricFamily:
    family = GaugeMetricFamily(f"{PREFIX}_{name}", doc)
    number = _number(value)
    family.add_metric([], math.nan if number is None else number)
    return family


def _counter(name: str, doc: str, value: object) -> CounterMetricFamily:
    family = CounterMetricFamily(f"{PREFIX}_{name}", doc)
    number = _number(value)
    family.add_metric([], 0.0 if number is None else number)
    return family


def _loop_metrics(stats: Mapping[str, Any]) -> Iterator[Metric]:
    yield _gauge(
        "loop_running", "1 while the control loop thread runs", bool(stats.get("running")) * 1
    )
    yield _counter("loop_ticks", "control ticks run", stats.get("ticks"))
    yield _counter("loop_overruns", "ticks that missed their deadline", stats.get("overruns"))
    yield _counter("loop_tick_errors", "ticks that raised", stats.get("tick_errors"))
    yield _counter("loop_hand_faults", "ticks with a hand fault", stats.get("hand_faults"))
    yield _gauge("loop_rate_hz", "measured loop rate over the recent window", stats.get("rate_hz"))
    yield _gauge("loop_target_rate_hz", "configured loop rate", stats.get("target_rate_hz"))
    cost = _number(stats.get("tick_cost_mean_ms"))
    yield _gauge(
        "loop_tick_cost_seconds",
        "mean compute time of a tick",
        None if cost is None else cost / 1e3,
    )
    late = GaugeMetricFamily(
        f"{PREFIX}_loop_lateness_seconds",
        "tick lateness past its deadline over the recent window (quantile 1 = max)",
        labels=["quantile"],
    )
    for quantile, key in (
        ("0.5", "lateness_p50_ms"),
        ("0.99", "lateness_p99_ms"),
        ("1", "lateness_max_ms"),
    ):
        value = _number(stats.get(key))
        late.add_metric([quantile], math.nan if value is None else value / 1e3)
    yield late


def _safety_metrics(safety: Mapping[str, Any], by_cause: Mapping[str, int]) -> Iterator[Metric]:
    yield _gauge(
        "safety_tripped",
        "1 while a latched trip holds the torque at zero",
        bool(safety.get("tripped")) * 1,
    )
    yield _counter("safety_trips", "latched safety trips", safety.get("trips"))
    family = CounterMetricFamily(
        f"{PREFIX}_safety_trips_by_cause", "latched safety trips by cause", labels=["cause"]
    )
    for cause, count in sorted(by_cause.items()):
        family.add_metric([cause], float(count))
    yield family
    yield _counter(
        "safety_torque_limited_ticks",
        "ticks whose torque was clamped",
        safety.get("torque_limited_ticks"),
    )
    yield _counter("safety_watchdog_trips", "loop watchdog trips", safety.get("watchdog_trips"))
    yield _gauge("emg_stale", "1 while the EMG stream is stale", bool(safety.get("emg_stale")) * 1)


TRUST_LEVEL_CODES = {"unknown": -1.0, "good": 0.0, "degraded": 1.0, "do-not-trust": 2.0}
"""``myohand_trust_level``: -1 unknown, 0 good, 1 degraded, 2 do-not-trust."""


def _trust_metrics(trust: Mapping[str, Any]) -> Iterator[Metric]:
    level = TRUST_LEVEL_CODES.get(str(trust.get("level")), -1.0)
    yield _gauge(
        "trust_level", "estimate trust: -1 unknown, 0 good, 1 degraded, 2 do-not-trust", level
    )
    yield _gauge(
        "trust_identified",
        "1 when the belief comes from an identification on the hand",
        (trust.get("source") == "identified") * 1,
    )
    yield _gauge(
        "trust_bias_nmm", "bias of the shown grip at the current angle, N·mm", trust.get("bias_nmm")
    )
    yield _gauge(
        "trust_band_halfwidth_nmm",
        "half-width of the trust band, N·mm",
        trust.get("band_halfwidth_nmm"),
    )
    yield _gauge(
        "trust_damping_ratio", "believed true damping over the model's", trust.get("damping_ratio")
    )
    yield _gauge(
        "trust_critical_damping_ratio",
        "damping ratio below which the free loop is unstable",
        trust.get("critical_damping_ratio"),
    )
    yield _gauge(
        "trust_free_residual_nmm",
        "RMS of the estimate in free motion, N·mm",
        trust.get("free_residual_rms_nmm"),
    )


def _hand_metrics(stats: Mapping[str, Any]) -> Iterator[Metric]:
    family = CounterMetricFamily(
        f"{PREFIX}_hand_link_errors", "serial link errors by kind", labels=["kind"]
    )
    for key in LINK_ERROR_KEYS:
        value = _number(stats.get(key))
        if value is not None:
            family.add_metric([key], value)
    yield family
    state = stats.get("state")
    if state is not None:
        up = str(state).lower().rsplit(".", 1)[-1] == "connected"
        yield _gauge("hand_link_up", "1 while the serial link is connected", float(up))


def _emg_metrics(stats: Mapping[str, Any]) -> Iterator[Metric]:
    yield _counter("emg_dropouts", "gaps in the EMG stream", stats.get("dropouts"))
    yield _counter("emg_errors", "EMG source errors", stats.get("errors"))


def _ws_metrics(stats: Mapping[str, Any]) -> Iterator[Metric]:
    yield _gauge("ws_clients", "connected telemetry websocket clients", stats.get("clients"))
    yield _counter(
        "ws_connections", "telemetry websocket connections", stats.get("connections_total")
    )
    yield _counter(
        "ws_frames_published", "samples frames published to clients", stats.get("frames_published")
    )
    yield _gauge(
        "ws_dropped_samples",
        "samples dropped (drop-oldest) for the connected clients",
        stats.get("dropped_samples"),
    )


def _latency_metrics(budget: Mapping[str, Any]) -> Iterator[Metric]:
    family = GaugeMetricFamily(
        f"{PREFIX}_latency_seconds",
        "latency budget per stage over its sliding window (stages in pipeline order)",
        labels=["stage", "quantile"],
    )
    for stage in budget.get("stages") or ():
        for quantile, key in (("0.5", "p50_ms"), ("0.95", "p95_ms")):
            value = _number(stage.get(key))
            family.add_metric(
                [str(stage.get("stage")), quantile], math.nan if value is None else value / 1e3
            )
    yield family


def _security_metrics(stats: Mapping[str, Any]) -> Iterator[Metric]:
    family = CounterMetricFamily(
        f"{PREFIX}_security_refusals", "requests and commands refused, by reason", labels=["code"]
    )
    for code, count in sorted(dict(stats.get("refusals") or {}).items()):
        family.add_metric([str(code)], float(count))
    yield family
    yield _gauge(
        "operator_lease_held",
        "1 while an operator holds the lease",
        bool(stats.get("lease_held")) * 1,
    )
    yield _counter(
        "operator_lease_takeovers", "operator lease take-overs", stats.get("lease_takeovers")
    )


def build_registry(
    context: ContextSource, *, security: Callable[[], Any] | None = None
) -> tuple[CollectorRegistry, ConsoleCollector]:
    """A dedicated registry holding one :class:`ConsoleCollector` (never the global one)."""
    registry = CollectorRegistry(auto_describe=False)
    collector = ConsoleCollector(context, security=security)
    registry.register(collector)
    return registry, collector


def install_metrics(app: Any) -> ConsoleCollector:
    """Give ``app`` its registry (``app.state.metrics_registry``) and ``GET /metrics``.

    The collector reads ``app.state.ctx`` and ``app.state.security`` at each scrape. Trips
    are counted from the first scrape on, plus those still in the bus's recent history;
    ``collector.trips.attach(console.events)`` in the lifespan counts every one.
    """
    from server.routes import metrics as metrics_route

    registry, collector = build_registry(
        lambda: getattr(app.state, "ctx", None),
        security=lambda: getattr(app.state, "security", None),
    )
    app.state.metrics_registry = registry
    app.state.metrics_collector = collector
    app.include_router(metrics_route.router)
    return collector
