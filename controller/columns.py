"""The sample columns: one control tick's sample, by name and in order.

The one definition behind the CSV header, the telemetry fields (ring, websocket frames) and
the trial store's ``samples`` table (docs/design.md, "Sample columns"). ``xi_true_nmm`` is
NaN (empty/null) on real hardware. A module of its own so that the store and the runtime
can import it without the simulator.
"""

SAMPLE_COLUMNS: tuple[str, ...] = (
    "t_s",
    "emg",
    "alpha_nmm",
    "xi_hat_nmm",
    "xi_true_nmm",
    "theta_rad",
    "torque_nmm",
    "feedback_level",
)
