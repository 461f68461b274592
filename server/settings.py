"""Server settings (pydantic-settings, environment prefix ``MYOHAND_``).

Built by ``myohand serve`` (or a test) and passed to :func:`server.app.create_app`; nothing
creates settings at import time. Access control (token, lease, limits) is enforced by
:mod:`server.security` from these fields. Every field can be set from the environment, e.g.
``MYOHAND_PORT=9000`` or ``MYOHAND_HAND=serial:///dev/ttyACM0``.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Annotated, Literal

from pydantic import BeforeValidator, Field, field_validator
from pydantic_settings import BaseSettings, NoDecode, SettingsConfigDict

from server.security.hosts import is_loopback_host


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
    """Everything ``myohand serve`` can be told; defaults are the paper's set-up.

    Units are in the field names; see DESIGN.md §2.
    """

    model_config = SettingsConfigDict(env_prefix="MYOHAND_", extra="forbid", frozen=True)

    # network
    host: str = "127.0.0.1"
    port: int = Field(default=8000, ge=0, le=65535)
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
    max_body_bytes: int = Field(default=64 * 1024, ge=1024, le=1 << 24)
    max_trial_body_bytes: int = Field(
        default=1 << 20, ge=1024, le=1 << 26, description="POST /api/trials body limit"
    )
    ws_connections_per_peer: int = Field(
        default=16, ge=1, le=10000, description="websocket connections per peer address"
    )
    ws_connections_total: int = Field(
        default=64, ge=1, le=100000, description="websocket connections in total"
    )
    log_format: Literal["text", "json"] = "text"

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
    data_dir: Path = Path("./data")
    web_dir: Path | None = Field(default=None, description="built page (default: web/dist)")
    lsl_outlet: bool = Field(
        default=False, description="publish grip, target, angle and feedback as an LSL stream"
    )
    lsl_outlet_name: str = Field(default="myohand", min_length=1, max_length=64)
    # studies (server/routes/studies.py)
    max_study_runs: int = Field(default=100_000, ge=1, le=10_000_000, description="runs per study")
    study_jobs: int = Field(default=1, ge=1, le=64, description="worker processes per study")
    study_scheduler: str | None = Field(
        default=None,
        pattern=r"^(tcp|tls)://\S+$",
        description="Dask scheduler tcp://HOST:8786 for studies (default: local processes)",
    )

    # loop
    rate_hz: float = Field(default=1000.0, gt=0, le=20000)
    spin_s: float = Field(default=2e-4, ge=0, le=0.01, description="busy-wait before each deadline")
    gil_switch_interval_s: float = Field(
        default=5e-5, gt=0, le=0.01, description="sys.setswitchinterval while the loop runs"
    )
    loop_rt_priority: int = Field(
        default=50,
        ge=0,
        le=99,
        description="SCHED_FIFO priority of the loop thread, 0 = off; where the OS refuses it "
        "(no CAP_SYS_NICE or RLIMIT_RTPRIO) the loop logs a warning and runs at normal priority",
    )
    seed: int = 0
    loop_process: bool = Field(
        default=True,
        description="run the control loop in its own process (controller.runtime.process), "
        "out of reach of the server's GIL; false runs it as a thread of the server",
    )
    loop_cpu: Literal["auto", "off"] | Annotated[int, Field(ge=0)] = Field(
        default="auto",
        description="CPU of the loop process (loop_process only): 'auto' takes the last "
        "allowed CPU when there are two or more and keeps the server off it, an int picks it, "
        "'off' leaves placement to the OS",
    )
    loop_cpu_idle: Literal["poll", "os"] = Field(
        default="poll",
        description="'poll' keeps the loop's own CPU (loop_cpu placed it alone) out of its "
        "idle states while the console runs, so no tick waits for the CPU to wake up (the "
        "per-CPU PM QoS file pm_qos_resume_latency_us, restored at stop; not writable: a "
        "warning); 'os' leaves the CPU's idle states to the OS",
    )

    # simulated object and plant
    object_kind: Literal["none", "sponge", "rigid"] = "sponge"
    object_contact_rad: float = 0.35
    object_stiffness_nmm_per_rad: float = Field(default=300.0, gt=0)
    object_damping_nmms_per_rad: float = Field(default=0.2, ge=0)

    # controller (eq. 4 and 6) and set point (eq. 37)
    epsilon: float = Field(default=0.00408, gt=0)
    rho: float = Field(default=0.015, gt=0)
    setpoint_gain_nmm: float = -50.0
    setpoint_offset_nmm: float = -100.0
    setpoint_mode: Literal["proportional", "integrating"] = "proportional"

    # telemetry
    ws_frame_hz: float = Field(default=50.0, gt=0, le=1000)
    ws_status_hz: float = Field(default=2.0, gt=0, le=50)
    ws_queue_frames: int = Field(default=100, ge=2, le=100000, description="per-client queue")
    ws_max_message_bytes: int = Field(default=4096, ge=64, le=1 << 20)
    ring_capacity: int = Field(default=1 << 16, ge=1024, le=1 << 24)

    # safety (controller.runtime.supervisor.SafetyLimits)
    torque_limit_nmm: float = Field(default=400.0, gt=0)
    grip_limit_nmm: float = Field(default=300.0, gt=0)
    grip_trip_nmm: float = Field(default=450.0, gt=0)
    theta_min_rad: float = 0.0
    theta_max_rad: float = 1.6
    joint_margin_rad: float = Field(default=0.05, ge=0)
    alpha_slew_nmm_per_s: float = Field(default=5000.0, gt=0)
    # 0.1 s: the serial hand's own firmware watchdog, and above the 50-90 ms stalls a shared
    # 2-core machine shows (controller.runtime.supervisor.SafetyLimits explains).
    watchdog_s: float = Field(default=0.1, gt=0)
    emg_timeout_s: float = Field(default=0.25, gt=0)
    emg_stale_action: Literal["hold", "release"] = "hold"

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
