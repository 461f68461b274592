"""Server settings (pydantic-settings, environment prefix ``MYOHAND_``): the one source of
the console's defaults.

Built by ``myohand serve`` (or a test) and passed to :func:`server.app.create_app`; nothing
creates settings at import time. Every field can be set from the environment, e.g.
``MYOHAND_PORT=9000`` or ``MYOHAND_HAND=serial:///dev/ttyACM0``. ``myohand config`` prints
every setting with its value and where it came from; ``docs/configuration.md`` is generated
from this class (:mod:`server.config_doc`; a test checks it is current).

Where a setting configures a controller object (``ConsoleConfig``, ``SafetyLimits``,
``SetpointParams``, ``ContactParams``, ``ProcessOptions``), its default is read from that
object's own default, so the two cannot disagree; the only deliberate difference is
:data:`SERVER_OVERRIDES`. :data:`GROUPS` orders the settings for people (the loop-placement
knobs are one advanced block); :data:`ESSENTIAL` are the ten a lab user needs.
Units are in the field names (docs/design.md §2, "Units and signs").
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path
from typing import Annotated, Any, Literal

from pydantic import BeforeValidator, Field, field_validator
from pydantic_settings import BaseSettings, NoDecode, SettingsConfigDict

from controller.core.setpoint import SetpointParams
from controller.plant.contact import ContactKind, ContactParams
from controller.runtime.console import ConsoleConfig
from controller.runtime.process import ProcessOptions
from controller.runtime.supervisor import SafetyLimits
from server.security.hosts import is_loopback_host


def _default(cls: Any, name: str) -> Any:
    """The default of the dataclass field ``cls.name`` (the controller's own default)."""
    for f in dataclasses.fields(cls):
        if f.name == name:
            if f.default is not dataclasses.MISSING:
                return f.default
            if f.default_factory is not dataclasses.MISSING:
                return f.default_factory()
    raise LookupError(f"{cls.__name__}.{name} has no default")


_LIMITS = SafetyLimits()


def _comma_list(value: object) -> object:
    """``"a, b"`` (an environment variable) -> ``("a", "b")``; a JSON list works too."""
    if isinstance(value, str):
        text = value.strip()
        if text.startswith("["):
            import json

            return tuple(json.loads(text))
        return tuple(part.strip() for part in text.split(",") if part.strip())
    return value


NameList = Annotated[tuple[str, ...], NoDecode, BeforeValidator(_comma_list)]


class Settings(BaseSettings):
    """Everything ``myohand serve`` can be told; defaults are the paper's set-up."""

    model_config = SettingsConfigDict(env_prefix="MYOHAND_", extra="forbid", frozen=True)

    # network
    host: str = Field(
        default="127.0.0.1", description="interface to listen on; beyond loopback needs a token"
    )
    port: int = Field(
        default=8000,
        ge=0,
        le=65535,
        description="HTTP port of the page, the API and the websockets",
    )
    viser_port: int = Field(default=8080, ge=0, le=65535, description="0 disables the 3D view")
    token: str | None = Field(
        default=None,
        description="bearer token: every /api and /ws request needs it (but /api/health and "
        "e-stop); required to listen beyond loopback",
    )
    allowed_hosts: NameList = Field(
        default=(),
        description="more names of this console for the Host check (comma-separated; "
        "'name' or 'name:port'); loopback and --host are always allowed",
    )
    allowed_origins: NameList = Field(
        default=(),
        description="more browser Origins allowed (the allowed hosts' own are); opens CORS",
    )

    # access (server.security): the operator lease, command rate, body sizes
    lease_mode: Literal["remote", "always", "never"] = Field(
        default="remote",
        description="who needs the operator lease while nobody holds it: 'remote' (a "
        "loopback client acts as the operator implicitly), 'always', 'never'",
    )
    lease_ttl_s: float = Field(default=15.0, gt=0, le=3600, description="lease lifetime, s")
    handover_timeout_s: float = Field(
        default=5.0, gt=0, le=60, description="how long a hand-over request waits for an answer, s"
    )
    commands_per_s: float = Field(
        default=100.0, gt=0, le=1e6, description="sustained state changes per client, 1/s"
    )
    commands_burst: int = Field(default=200, ge=1, le=1_000_000, description="burst of them")
    max_body_bytes: int = Field(
        default=64 * 1024,
        ge=1024,
        le=1 << 24,
        description="largest request body, bytes; beyond: 413",
    )
    max_trial_body_bytes: int = Field(
        default=1 << 20, ge=1024, le=1 << 26, description="POST /api/trials body limit"
    )
    ws_connections_per_peer: int = Field(
        default=16, ge=1, le=10000, description="websocket connections per peer address"
    )
    ws_connections_total: int = Field(
        default=64, ge=1, le=100000, description="websocket connections in total"
    )
    log_format: Literal["text", "json"] = Field(
        default="text", description="log lines as 'text' or 'json' (one object per line)"
    )

    # bounds on what a request may make the server hold or do
    max_trial_samples: int = Field(
        default=20_000_000,
        ge=1000,
        le=1_000_000_000,
        description="largest trial, duration_s x rate_hz samples (REST); beyond: 422",
    )
    max_recording_s: float = Field(
        default=3600.0, gt=0, le=7 * 86400, description="longest live recording, s"
    )
    max_queued_trials: int = Field(
        default=8, ge=1, le=1000, description="trials waiting to run; beyond: 429"
    )
    emg_script_dir: Path | None = Field(
        default=None,
        description="folder of EMG script files the API may open (default <data_dir>/scripts)",
    )
    allow_serial_url_handlers: bool = Field(
        default=False,
        description="let the API open pyserial URLs (socket://, rfc2217://, loop://, ...) as EMG "
        "devices; for tests only",
    )

    # devices
    hand: str = Field(default="sim", description="'sim' or 'serial://DEVICE'")
    emg: str = Field(default="slider", description="'slider' or a source URL for the EMG factory")
    data_dir: Path = Field(
        default=Path("./data"),
        description="where trials and studies are stored (SQLite), and EMG scripts under scripts/",
    )
    web_dir: Path | None = Field(default=None, description="built page (default: web/dist)")
    lsl_outlet: bool = Field(
        default=False, description="publish grip, target, angle and feedback as an LSL stream"
    )
    lsl_outlet_name: str = Field(
        default="myohand", min_length=1, max_length=64, description="name of the LSL outlet stream"
    )
    # studies (server/routes/studies.py)
    max_study_runs: int = Field(default=100_000, ge=1, le=10_000_000, description="runs per study")
    study_jobs: int = Field(default=1, ge=1, le=64, description="worker processes per study")
    study_scheduler: str | None = Field(
        default=None,
        pattern=r"^(tcp|tls)://\S+$",
        description="Dask scheduler tcp://HOST:8786 for studies (default: local processes)",
    )

    # loop
    rate_hz: float = Field(
        default=_default(ConsoleConfig, "rate_hz"),
        gt=0,
        le=20000,
        description="control loop rate, Hz",
    )
    seed: int = Field(default=0, description="seed of the simulated hand's encoder noise")

    # loop placement (advanced): where and how the 1 kHz loop runs; docs/configuration.md
    loop_process: bool = Field(
        default=True,
        description="run the control loop in its own process (controller.runtime.process), "
        "out of reach of the server's GIL; false runs it as a thread of the server",
    )
    loop_cpu: Literal["auto", "off"] | Annotated[int, Field(ge=0)] = Field(
        default="auto",
        description="CPU of the loop process (loop_process only): 'auto' takes the last "
        "allowed CPU when there are two or more and keeps the server's threads off it, an int "
        "picks it, 'off' leaves placement to the OS (/api/health: loop.process.cpu, "
        "server_cpus)",
    )
    loop_cpu_idle: Literal["poll", "os"] = Field(
        default="poll",
        description="'poll' keeps the loop's own CPU (loop_cpu placed it alone) out of its "
        "idle states while the console runs, so no tick waits for the CPU to wake up (the "
        "per-CPU PM QoS file pm_qos_resume_latency_us set to n/a, restored at stop or when "
        "the loop process dies; needs root or a writable file and /run/myohand, else a "
        "warning; /api/health shows loop.process.cpu_idle); 'os' leaves them to the OS",
    )
    loop_rt_priority: int = Field(
        default=50,
        ge=0,
        le=99,
        description="SCHED_FIFO priority of the loop thread, 0 = off; where the OS refuses it "
        "(no CAP_SYS_NICE or RLIMIT_RTPRIO) the loop logs a warning and runs at normal priority",
    )
    loop_nice: int = Field(
        default=_default(ProcessOptions, "nice"),
        ge=-20,
        le=19,
        description="niceness of the loop process (loop_process only; refused without "
        "CAP_SYS_NICE: logged), 0 leaves it",
    )
    spin_s: float = Field(
        default=_default(ConsoleConfig, "spin_s"),
        ge=0,
        le=0.01,
        description="busy-wait before each deadline, s",
    )
    gil_switch_interval_s: float = Field(
        default=_default(ProcessOptions, "switch_interval_s"),
        gt=0,
        le=0.01,
        description="sys.setswitchinterval while the loop runs, s",
    )

    # simulated object and plant
    object_kind: ContactKind = Field(
        default=_default(ContactParams, "kind"),
        description="object in the simulated hand: 'none', 'sponge' or 'rigid'",
    )
    object_contact_rad: float = Field(
        default=_default(ContactParams, "contact_rad"),
        description="angle of first contact with the object, rad",
    )
    object_stiffness_nmm_per_rad: float | None = Field(
        default=_default(ContactParams, "stiffness_nmm_per_rad"),
        gt=0,
        description="object stiffness, N·mm/rad (default: the kind's, 300 sponge, 1e5 rigid)",
    )
    object_damping_nmms_per_rad: float = Field(
        default=_default(ContactParams, "damping_nmms_per_rad"),
        ge=0,
        description="object damping, N·mm·s/rad",
    )

    # controller (eq. 4 and 6) and set point (eq. 37)
    epsilon: float = Field(
        default=_default(ConsoleConfig, "epsilon"),
        gt=0,
        description="cheap-control weight of the limiting LQR gain F_eps (eqs 2-4)",
    )
    rho: float = Field(
        default=_default(ConsoleConfig, "rho"),
        gt=0,
        description="time constant of the approximate inverse Q (eqs 5-6, 36), s",
    )
    setpoint_gain_nmm: float = Field(
        default=_default(SetpointParams, "gain_nmm"),
        description="set point map, eq. 37: alpha = gain · E + offset, N·mm",
    )
    setpoint_offset_nmm: float = Field(
        default=_default(SetpointParams, "offset_nmm"),
        description="set point map, eq. 37: offset, N·mm",
    )
    setpoint_mode: Literal["proportional", "integrating"] = Field(
        default=_default(SetpointParams, "mode"),
        description="'proportional' (eq. 37) or 'integrating' (E moves alpha at a rate)",
    )

    # telemetry
    ws_frame_hz: float = Field(
        default=50.0, gt=0, le=1000, description="telemetry frames per second to each page"
    )
    ws_status_hz: float = Field(
        default=2.0, gt=0, le=50, description="status frames per second (safety, loop health)"
    )
    ws_queue_frames: int = Field(default=100, ge=2, le=100000, description="per-client queue")
    ws_push_on_command: bool = Field(
        default=True,
        description="publish a frame as soon as a command's tick is in the ring (not at the "
        "next period)",
    )
    ws_max_message_bytes: int = Field(
        default=4096,
        ge=64,
        le=1 << 20,
        description="largest websocket message from a client, bytes; beyond: closed",
    )
    ring_capacity: int = Field(
        default=_default(ConsoleConfig, "ring_capacity"),
        ge=1024,
        le=1 << 24,
        description="telemetry samples kept in memory (65 s at 1 kHz)",
    )

    # safety (controller.runtime.supervisor.SafetyLimits)
    torque_limit_nmm: float = Field(
        default=_LIMITS.torque_limit_nmm,
        gt=0,
        description="largest motor torque magnitude, N·mm (the supervisor's bound on every write)",
    )
    grip_limit_nmm: float = Field(
        default=_LIMITS.grip_limit_nmm, gt=0, description="largest target magnitude |alpha|, N·mm"
    )
    grip_trip_nmm: float = Field(
        default=_LIMITS.grip_trip_nmm,
        gt=0,
        description="estimated grip |xi_hat| beyond which the supervisor trips, N·mm",
    )
    theta_min_rad: float = Field(
        default=_LIMITS.theta_min_rad, description="lower joint limit, rad"
    )
    theta_max_rad: float = Field(
        default=_LIMITS.theta_max_rad, description="upper joint limit, rad"
    )
    joint_margin_rad: float = Field(
        default=_LIMITS.joint_margin_rad,
        ge=0,
        description="zone inside each joint limit where the torque bound tapers, rad",
    )
    alpha_slew_nmm_per_s: float = Field(
        default=_LIMITS.alpha_slew_nmm_per_s,
        gt=0,
        description="largest rate of change of the target alpha, N·mm/s",
    )
    # 0.1 s: the serial hand's own firmware watchdog, and above the 50-90 ms stalls a shared
    # 2-core machine shows (controller.runtime.supervisor.SafetyLimits explains).
    watchdog_s: float = Field(
        default=_LIMITS.watchdog_s,
        gt=0,
        description="a loop tick stalled longer disables the hand, s",
    )
    emg_timeout_s: float = Field(
        default=_LIMITS.emg_timeout_s,
        gt=0,
        description="an EMG reading older than this is stale, s",
    )
    emg_stale_action: Literal["hold", "release"] = Field(
        default=_LIMITS.emg_stale_action,
        description="what a stale EMG stream does: 'hold' the last level or 'release'",
    )

    @field_validator("*", mode="after")
    @classmethod
    def _finite(cls, value: object) -> object:
        if isinstance(value, float) and not math.isfinite(value):
            raise ValueError("must be finite")
        return value

    @field_validator("allowed_origins")
    @classmethod
    def _no_wildcard(cls, value: tuple[str, ...]) -> tuple[str, ...]:
        if "*" in value or "null" in (v.strip().lower() for v in value):
            raise ValueError(
                "'*' and 'null' would let any web page the operator visits drive the hand; "
                "list the origins (scheme://host:port)"
            )
        return value

    @field_validator("hand")
    @classmethod
    def _hand_url(cls, value: str) -> str:
        if value != "sim" and not value.startswith("serial://"):
            raise ValueError(f"hand must be 'sim' or 'serial://DEVICE', got {value!r}")
        if value.startswith("serial://") and not value[len("serial://") :]:
            raise ValueError("hand 'serial://' needs a device, e.g. serial:///dev/ttyACM0")
        return value

    @property
    def is_loopback(self) -> bool:
        """Whether :attr:`host` only accepts connections from this machine.

        Listening beyond it needs a token: ``myohand serve`` checks that with
        :func:`server.security.check_bind_allowed` (the one place that refuses).
        """
        return is_loopback_host(self.host)

    @property
    def dt_s(self) -> float:
        """Loop period, s."""
        return 1.0 / self.rate_hz


SERVER_OVERRIDES: dict[str, tuple[str, object, object]] = {
    "loop_rt_priority": ("ConsoleConfig.rt_priority", 0, 50),
    "loop_cpu_idle": ("ProcessOptions.cpu_idle", "os", "poll"),
}
"""Settings whose default deliberately differs from the controller object's: ``name ->
(object field, library default, server default)``. A console a script builds runs its loop
at normal priority and leaves the CPU's idle states alone; the operator console asks for
SCHED_FIFO 50 and keeps its own CPU awake (both refused by the OS = a warning)."""

GROUPS: dict[str, tuple[str, ...]] = {
    "network": ("host", "port", "viser_port", "token", "allowed_hosts", "allowed_origins"),
    "devices and data": ("hand", "emg", "data_dir", "web_dir", "lsl_outlet", "lsl_outlet_name"),
    "logging": ("log_format",),
    "access: operator lease, command rate, body sizes": (
        "lease_mode",
        "lease_ttl_s",
        "handover_timeout_s",
        "commands_per_s",
        "commands_burst",
        "max_body_bytes",
        "max_trial_body_bytes",
        "ws_connections_per_peer",
        "ws_connections_total",
    ),
    "bounds on requests": (
        "max_trial_samples",
        "max_recording_s",
        "max_queued_trials",
        "emg_script_dir",
        "allow_serial_url_handlers",
    ),
    "studies": ("max_study_runs", "study_jobs", "study_scheduler"),
    "loop": ("rate_hz", "seed"),
    "loop placement (advanced)": (
        "loop_process",
        "loop_cpu",
        "loop_cpu_idle",
        "loop_rt_priority",
        "loop_nice",
        "spin_s",
        "gil_switch_interval_s",
    ),
    "simulated object": (
        "object_kind",
        "object_contact_rad",
        "object_stiffness_nmm_per_rad",
        "object_damping_nmms_per_rad",
    ),
    "controller and set point": (
        "epsilon",
        "rho",
        "setpoint_gain_nmm",
        "setpoint_offset_nmm",
        "setpoint_mode",
    ),
    "telemetry": (
        "ws_frame_hz",
        "ws_status_hz",
        "ws_queue_frames",
        "ws_push_on_command",
        "ws_max_message_bytes",
        "ring_capacity",
    ),
    "safety": (
        "torque_limit_nmm",
        "grip_limit_nmm",
        "grip_trip_nmm",
        "theta_min_rad",
        "theta_max_rad",
        "joint_margin_rad",
        "alpha_slew_nmm_per_s",
        "watchdog_s",
        "emg_timeout_s",
        "emg_stale_action",
    ),
}
"""Every setting in exactly one group, in the order docs/configuration.md lists them."""

ESSENTIAL: tuple[str, ...] = (
    "host",
    "port",
    "viser_port",
    "token",
    "allowed_hosts",
    "hand",
    "emg",
    "data_dir",
    "lsl_outlet",
    "torque_limit_nmm",
)
"""The ten settings a lab user needs (README's table); the rest are in docs/configuration.md."""
