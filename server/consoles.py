"""The server's console from its settings, in either mode.

- :func:`build_console` — hand, EMG manager and loop as a thread of the server
  (``loop_process=False``);
- :func:`build_process_console` — that very console built in a child process by
  :class:`controller.runtime.process.ProcessConsole` (the default): the factory passed to the
  child is :func:`build_console` itself, so both modes build the same console.

Both return a :class:`~controller.runtime.port.ConsolePort`, the only console type the routes
and services see.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Literal

from controller.core.feedback import FeedbackParams
from controller.core.setpoint import SetpointParams
from controller.devices.emg.manager import EmgManager
from controller.plant.contact import ContactParams
from controller.plant.true_plant import TruePlantParams
from controller.runtime.console import Console, ConsoleConfig
from controller.runtime.factory import make_hand
from controller.runtime.port import ConsolePort
from controller.runtime.process import ProcessConsole, ProcessOptions, plan_loop_cpu
from controller.runtime.supervisor import SafetyLimits
from server.logging_setup import JsonFormatter
from server.settings import Settings

ConsoleFactory = Callable[[Settings], ConsolePort]


def console_config(settings: Settings) -> ConsoleConfig:
    """The console's configuration from the server settings."""
    return ConsoleConfig(
        rate_hz=settings.rate_hz,
        spin_s=settings.spin_s,
        epsilon=settings.epsilon,
        rho=settings.rho,
        setpoint=SetpointParams(
            gain_nmm=settings.setpoint_gain_nmm,
            offset_nmm=settings.setpoint_offset_nmm,
            mode=settings.setpoint_mode,
        ),
        feedback=FeedbackParams(),
        limits=SafetyLimits(
            torque_limit_nmm=settings.torque_limit_nmm,
            grip_limit_nmm=settings.grip_limit_nmm,
            grip_trip_nmm=settings.grip_trip_nmm,
            theta_min_rad=settings.theta_min_rad,
            theta_max_rad=settings.theta_max_rad,
            joint_margin_rad=settings.joint_margin_rad,
            alpha_slew_nmm_per_s=settings.alpha_slew_nmm_per_s,
            watchdog_s=settings.watchdog_s,
            emg_timeout_s=settings.emg_timeout_s,
            emg_stale_action=settings.emg_stale_action,
        ),
        ring_capacity=settings.ring_capacity,
        rt_priority=settings.loop_rt_priority,
    )


def build_console(settings: Settings) -> Console:
    """Hand, EMG source and loop from the settings (devices built, not opened)."""
    plant = TruePlantParams(
        theta_min_rad=settings.theta_min_rad,
        theta_max_rad=settings.theta_max_rad,
        contact=ContactParams(
            kind=settings.object_kind,
            contact_rad=settings.object_contact_rad,
            stiffness_nmm_per_rad=settings.object_stiffness_nmm_per_rad,
            damping_nmms_per_rad=settings.object_damping_nmms_per_rad,
        ),
    )
    hand = make_hand(settings.hand, plant=plant, seed=settings.seed, dt_s=settings.dt_s)
    # The manager is the loop's EMG source and switches the device behind it at run time
    # (PUT /api/emg/source); its slider is what PUT /api/emg sets.
    emg_source = EmgManager(url=settings.emg)
    return Console(hand, emg_source, console_config(settings), plant=plant)


def process_options(settings: Settings) -> ProcessOptions:
    """Where and how the loop process runs, from the settings' loop-placement block.

    ``loop_cpu`` places the child (:func:`~controller.runtime.process.plan_loop_cpu`;
    ``ValueError`` for a CPU this process may not use); ``loop_cpu_idle`` keeps a CPU the
    loop has to itself awake (never one it shares with the server).
    """
    cpu, isolate = plan_loop_cpu(settings.loop_cpu)
    cpu_idle: Literal["os", "poll"] = settings.loop_cpu_idle if isolate else "os"
    return ProcessOptions(
        switch_interval_s=settings.gil_switch_interval_s,
        nice=settings.loop_nice,
        cpu=cpu,
        isolate=isolate,
        cpu_idle=cpu_idle,
        log_formatter=JsonFormatter if settings.log_format == "json" else None,
    )


def build_process_console(settings: Settings) -> ProcessConsole:
    """The server's console with its loop in a child process that runs
    :func:`build_console` ``(settings)``. Raises
    :class:`~controller.runtime.process.LoopProcessError` (the child's exception as its
    cause) if it cannot be built, ``ValueError`` for a ``loop_cpu`` this process may not use.
    """
    return ProcessConsole(build_console, settings, process_options(settings))


def select_console_factory(settings: Settings) -> ConsoleFactory:
    """:func:`build_process_console` (the default) or, with ``loop_process=False``,
    :func:`build_console`."""
    return build_process_console if settings.loop_process else build_console
