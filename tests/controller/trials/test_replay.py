"""Replays (controller/trials/replay.py): a stored trial's recorded EMG through the fast
simulator, unchanged (fast: bit for bit; live: within 1 % of the step) or with overrides."""

from __future__ import annotations

import sqlite3
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from pydantic import ValidationError

from controller.devices.emg.slider import SliderEmg
from controller.devices.simulated import SimulatedHand
from controller.runtime.console import Console
from controller.sim import PRESETS, SAMPLE_COLUMNS, Scenario, simulate
from controller.trials.replay import ReplayRequest, compare, trace_levels
from controller.trials.service import (
    TrialConflict,
    TrialNotFound,
    TrialService,
    run_fast_inline,
    run_replay_inline,
)
from controller.trials.store import DB_FILENAME, SCHEMA_VERSION, TrialStore, migrate


@pytest.fixture
def store(tmp_path: Path) -> Iterator[TrialStore]:
    s = TrialStore(tmp_path / "data")
    yield s
    s.close()


def _paper(**changes: object) -> dict:
    return {**PRESETS["paper-grasp"], "seed": 5, **changes}


def test_an_unchanged_replay_of_a_fast_trial_reproduces_it_bit_for_bit(store: TrialStore) -> None:
    # Sensor noise and quantisation on: the same seed must give the same draws.
    doc = _paper(hand={"noise_rad": 2e-4, "encoder_counts_per_rad": 4000}, seed=17)
    source = run_fast_inline(store, doc)
    replay = run_replay_inline(store, source.id, {})
    assert replay.status == "done", replay.error
    assert replay.source_id == source.id and replay.pace == "fast"
    _, a = store.read_samples(source.id)
    _, b = store.read_samples(replay.id)
    for name in SAMPLE_COLUMNS:
        np.testing.assert_array_equal(b[name], a[name], err_msg=name)
    assert replay.metrics is not None and source.metrics is not None
    assert replay.metrics["segments"] == source.metrics["segments"]
    comparison = replay.metrics["replay"]
    assert comparison["source_id"] == source.id
    assert set(comparison["samples"]["max_abs_diff"].values()) == {0.0}
    assert all(row["diff"] in (0.0, None) for row in comparison["summary"].values())
    # The replay's document names its source; the levels are the source's emg column.
    assert replay.protocol["emg"]["kind"] == "trace"
    assert replay.protocol["emg"]["trial_id"] == source.id
    assert replay.snapshot is not None and replay.snapshot["replay"]["base"] == "protocol"
    # The source is untouched.
    again = store.get_trial(source.id)
    assert (again.status, again.n_samples, again.metrics) == ("done", 10_000, source.metrics)


def test_a_replay_with_another_epsilon_differs_and_says_by_how_much(store: TrialStore) -> None:
    source = run_fast_inline(store, _paper())
    replay = run_replay_inline(store, source.id, {"epsilon": 0.008, "name": "eps 0.008"})
    assert replay.status == "done" and replay.name == "eps 0.008"
    assert replay.protocol["controller"]["epsilon"] == 0.008
    expected = simulate(
        {**_paper(), "controller": {"epsilon": 0.008, "rho": 0.015}, "name": "x"}
    ).columns
    _, b = store.read_samples(replay.id)
    for name in SAMPLE_COLUMNS:  # the same as simulating the document with that epsilon
        np.testing.assert_array_equal(b[name], expected[name], err_msg=name)
    comparison = replay.metrics["replay"]
    diffs = comparison["samples"]["max_abs_diff"]
    assert diffs["alpha_nmm"] == 0.0  # the same EMG, the same map: the same target
    assert diffs["xi_true_nmm"] > 1.0  # another controller: another grip
    seg = comparison["segments"][1]
    src, rep = seg["settling_time_s"]["source"], seg["settling_time_s"]["replay"]
    assert seg["settling_time_s"]["diff"] == pytest.approx(rep - src)
    assert src != rep
    assert replay.snapshot["replay"]["overrides"] == {"epsilon": 0.008}


def test_overrides_reach_the_document(store: TrialStore) -> None:
    source = run_fast_inline(store, _paper(duration_s=2.0))
    body = {"gain_nmm": -80.0, "offset_nmm": -90.0, "mode": "integrating", "object_kind": "rigid",
            "contact_rad": 0.5, "stiffness_nmm_per_rad": 900.0, "k_scale": 1.2, "c_scale": 0.9,
            "rho": 0.02, "seed": 3}  # fmt: skip
    replay = run_replay_inline(store, source.id, body)
    doc = Scenario.model_validate(replay.protocol)
    assert (doc.setpoint.gain_nmm, doc.setpoint.offset_nmm, doc.setpoint.mode) == (
        -80.0, -90.0, "integrating"
    )  # fmt: skip
    assert (doc.object.kind, doc.object.contact_rad, doc.object.stiffness_nmm_per_rad) == (
        "rigid", 0.5, 900.0
    )  # fmt: skip
    assert (doc.hand.k_scale, doc.hand.c_scale, doc.controller.rho, doc.seed) == (1.2, 0.9, 0.02, 3)
    _, b = store.read_samples(replay.id)
    assert b["alpha_nmm"][-1] != -100.0 - 50.0 * 0.6  # another map, another target


def test_bad_requests_name_the_field_and_sources_must_have_ended(store: TrialStore) -> None:
    for body, field in (
        ({"epsilon": 0}, "epsilon"),
        ({"rho": float("nan")}, "rho"),
        ({"mode": "bang-bang"}, "mode"),
        ({"stiffness_nmm_per_rad": -1}, "stiffness_nmm_per_rad"),
        ({"k_scale": 100}, "k_scale"),
        ({"colour": "red"}, "colour"),
    ):
        with pytest.raises(ValidationError) as err:
            ReplayRequest.model_validate(body)
        assert err.value.errors()[0]["loc"] == (field,)
    with pytest.raises(TrialNotFound):
        run_replay_inline(store, "0123456789ab", {})
    tid = store.create_trial(_paper(), pace="fast")  # queued, no samples
    with pytest.raises(TrialConflict, match="queued"):
        run_replay_inline(store, tid, {})
    store.finish_trial(tid, "aborted")
    with pytest.raises(TrialConflict, match="no samples"):
        run_replay_inline(store, tid, {})


def test_trace_levels_hold_over_gaps() -> None:
    seq = np.array([0, 1, 2, 5, 6])
    emg = np.array([0.1, 0.2, np.nan, 0.5, 0.6])
    np.testing.assert_array_equal(
        trace_levels(seq, emg, 8), [0.1, 0.2, 0.2, 0.2, 0.2, 0.5, 0.6, 0.6]
    )
    np.testing.assert_array_equal(trace_levels(np.array([2]), np.array([0.4]), 4), [0, 0, 0.4, 0.4])


def test_the_trace_kind_is_backwards_compatible_and_validated() -> None:
    # Documents without emg.kind, and steps documents, are as before (errors name emg.steps).
    assert (
        Scenario.model_validate({"duration_s": 1, "emg": {"steps": [[0, 0.5]]}}).emg.kind == "steps"
    )
    with pytest.raises(ValidationError) as err:
        Scenario.model_validate({"duration_s": 1, "emg": {"steps": [[0, 0], [-1, 1]]}})
    assert err.value.errors()[0]["loc"] == ("emg", "steps")
    # An inline trace runs in the simulator like the equivalent steps, tick for tick.
    levels = [0.0] * 300 + [0.6] * 400 + [1.0] * 300
    trace = simulate({"duration_s": 1.0, "emg": {"kind": "trace", "levels": levels}})
    steps = simulate({"duration_s": 1.0, "emg": {"steps": [[0, 0], [0.3, 0.6], [0.7, 1.0]]}})
    for name in SAMPLE_COLUMNS:
        np.testing.assert_array_equal(trace.columns[name], steps.columns[name], err_msg=name)
    for bad, field in (
        ({"kind": "trace"}, ("emg",)),
        ({"kind": "trace", "levels": [0.1], "trial_id": "0123456789ab"}, ("emg",)),
        ({"kind": "trace", "levels": [0.1, -2]}, ("emg", "levels")),
        ({"kind": "trace", "trial_id": "../etc"}, ("emg", "trial_id")),
        ({"kind": "trace", "levels": [0.1], "settle_s": 1e6}, ("emg", "settle_s")),
    ):
        with pytest.raises(ValidationError) as err:
            Scenario.model_validate({"duration_s": 1, "emg": bad})
        assert err.value.errors()[0]["loc"] == field, bad
    # A trace naming a stored trial needs the store.
    with pytest.raises(ValueError, match="trial store"):
        simulate({"duration_s": 1, "emg": {"kind": "trace", "trial_id": "0123456789ab"}})


def test_settle_s_starts_a_trace_settled() -> None:
    levels = [0.6] * 500
    cold = simulate({"duration_s": 0.5, "emg": {"kind": "trace", "levels": levels}}).columns
    warm = simulate(
        {"duration_s": 0.5, "emg": {"kind": "trace", "levels": levels, "settle_s": 5.0}}
    ).columns
    assert cold["theta_rad"][0] == 0.0 and cold["xi_true_nmm"][0] == 0.0
    target = -100.0 - 50.0 * 0.6
    assert abs(warm["xi_true_nmm"][0] - target) < 0.01 * 30.0
    assert np.max(np.abs(warm["xi_true_nmm"] - target)) < 0.01 * 30.0


def test_compare_reports_the_differences() -> None:
    n = 100
    src = {c: np.zeros(n) for c in SAMPLE_COLUMNS}
    src["alpha_nmm"] = np.where(np.arange(n) < 50, -100.0, -130.0)
    rep = {c: v.copy() for c, v in src.items()}
    rep["xi_true_nmm"][70] = 0.3
    seg = {"index": 0, "t_start_s": 0.0, "t_end_s": 1.0, "settling_time_s": 0.5}
    out = compare(
        {"segments": [seg], "summary": {"worst_settling_time_s": 0.5}},
        {"segments": [{**seg, "settling_time_s": 0.7}], "summary": {"worst_settling_time_s": 0.7}},
        np.arange(n),
        src,
        rep,
    )
    assert out["samples"]["max_abs_diff"]["xi_true_nmm"] == pytest.approx(0.3)
    assert out["samples"]["target_span_nmm"] == 30.0
    assert out["samples"]["max_abs_diff_rel_span"]["xi_true_nmm"] == pytest.approx(0.01)
    assert out["segments"][0]["settling_time_s"]["diff"] == pytest.approx(0.2)
    assert out["summary"]["worst_settling_time_s"]["diff"] == pytest.approx(0.2)


def test_schema_v5_migrates_an_old_store_and_keeps_its_trials(tmp_path: Path) -> None:
    path = tmp_path / DB_FILENAME
    conn = sqlite3.connect(path, isolation_level=None)
    assert migrate(conn, target=4) == 4
    conn.execute(
        "INSERT INTO trials (id, name, status, pace, created_at, protocol, kind) VALUES "
        "('0123456789ab', 'v4 trial', 'done', 'fast', '2026-01-01T00:00:00+00:00', "
        "'{\"duration_s\": 0.002}', 'scripted')"
    )
    for i in range(2):
        conn.execute(
            "INSERT INTO samples (trial_id, seq, t_s, emg, alpha_nmm, xi_hat_nmm, xi_true_nmm, "
            f"theta_rad, torque_nmm, feedback_level) VALUES ('0123456789ab', {i}, {i / 1000}, "
            "0.5, -125, 0, 0, 0, 0, 0)"
        )
    conn.close()
    with TrialStore(tmp_path) as store:
        assert store.schema_version == SCHEMA_VERSION >= 5
        old = store.get_trial("0123456789ab")
        assert old.source_id is None and old.as_dict()["source_id"] is None
        assert old.n_samples == 2
        replay = run_replay_inline(store, old.id, {})
        assert replay.status == "done", replay.error
        assert [r.id for r in store.list_trials(source_id=old.id)] == [replay.id]
        assert store.integrity_check() == "ok"


# -- live ---------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def console() -> Iterator[Console]:
    """A running console: simulated hand on the default sponge, slider EMG, 1 kHz."""
    c = Console(SimulatedHand(), SliderEmg())
    c.start()
    time.sleep(2.5)  # let the hand close and settle on the sponge at E = 0
    yield c
    c.stop()


def _untripped(store: TrialStore, console: Console, record: Any, attempts: int = 3) -> Any:
    """A finished live trial from ``record()`` whose loop did not trip. On a loaded machine the
    loop can stall past the watchdog (a trip disables the hand: physics a replay does not
    model, and says so in its notes); then the console is reset and the trial recorded again."""
    reasons = []
    for _ in range(attempts):
        if console.safety()["tripped"]:  # tripped before the trial: not a session to replay
            console.reset()
            time.sleep(2.0)
        live = record()
        assert live.status == "done", live.error
        trips = [e for e in store.events(live.id) if e["kind"] == "trip"]
        if not trips:
            return live
        reasons.append(trips[0]["cause"].get("message", "trip"))
        console.reset()
        time.sleep(2.0)  # settle again
    pytest.fail(f"the live loop tripped in every attempt: {reasons}")


def test_an_unchanged_replay_of_a_live_recording_is_within_1_percent_of_the_step(
    store: TrialStore, console: Console
) -> None:
    steps = [[0.0, 0.0], [0.6, 0.6], [1.6, 1.0], [2.4, 0.2]]
    with TrialService(store, console, fast_mode="thread", flush_interval_s=0.1) as service:

        def record() -> Any:
            doc = {"duration_s": 3.0, "pace": "realtime", "emg": {"kind": "steps", "steps": steps}}
            return service.wait(service.create(doc).id, timeout_s=30)

        live = _untripped(store, console, record)
        replay = service.replay(live.id, {})
        replay = service.wait(replay.id, timeout_s=60)
        assert replay.status == "done", replay.error
    seq, a = store.read_samples(live.id)
    _, b = store.read_samples(replay.id)
    assert len(b["t_s"]) == int(seq[-1]) + 1 == 3000
    # The replay used exactly the recorded level at every tick.
    np.testing.assert_array_equal(b["emg"][seq], a["emg"])
    step = 50.0 * 0.8  # the largest target step: E 0.2 -> 1.0 is 40 N·mm, and the span
    target_diff = np.max(np.abs(b["alpha_nmm"][seq] - a["alpha_nmm"]))
    grip_diff = np.max(np.abs(b["xi_true_nmm"][seq] - a["xi_true_nmm"]))
    assert target_diff <= 0.01 * step, target_diff
    assert grip_diff <= 0.01 * step, grip_diff
    samples = replay.metrics["replay"]["samples"]
    assert samples["target_span_nmm"] == pytest.approx(50.0)
    assert samples["max_abs_diff"]["xi_true_nmm"] == pytest.approx(grip_diff)
    info = replay.snapshot["replay"]
    assert info["base"] == "snapshot" and info["settle_s"] > 0
    assert any("settle" in n or "first level" in n for n in info["notes"])
    assert any("slew" in n for n in info["notes"])  # the supervisor's slew, carried over
    # A different controller on the same recording is visibly different.
    other = run_replay_inline(store, live.id, {"epsilon": 0.02})
    assert other.metrics["replay"]["samples"]["max_abs_diff"]["xi_true_nmm"] > 0.05 * step


def test_a_running_live_trial_cannot_be_replayed(store: TrialStore, console: Console) -> None:
    with TrialService(store, console, fast_mode="thread", flush_interval_s=0.1) as service:
        rec = service.create({"kind": "recording", "name": "live"})
        try:
            with pytest.raises(TrialConflict, match="running"):
                service.replay(rec.id, {})
        finally:
            service.stop_recording(rec.id)
        done = service.get(rec.id)
        assert done.status == "done" and done.n_samples > 0
        replay = service.wait(service.replay(rec.id, {}).id, timeout_s=60)
        assert replay.status == "done", replay.error
        assert replay.n_samples >= done.n_samples


def test_a_recording_of_a_device_like_emg_source_replays_within_1_percent(
    store: TrialStore,
) -> None:
    """A recording whose EMG comes from a source the trial does not drive (a script on the
    wall clock, as a device or LSL stream would be): its level changes land on whatever tick
    the loop polled them, and the replay uses the recorded level of each tick."""
    from controller.devices.emg.script import ScriptedEmg

    console = Console(SimulatedHand(), ScriptedEmg([[0.0, 0.2], [4.0, 0.9]], loop_s=8.0))
    console.start()
    try:
        with TrialService(store, console, fast_mode="thread", flush_interval_s=0.1) as service:

            def record() -> Any:
                # From script time 2.5 s (settled at E = 0.2) over the change at 4 s.
                elapsed = (time.monotonic() - started) % 8.0
                time.sleep((2.5 - elapsed) % 8.0)
                rec = service.create({"kind": "recording", "name": "script source"})
                time.sleep(3.0)
                return service.stop_recording(rec.id)

            started = time.monotonic()
            live = _untripped(store, console, record)
            replay = service.wait(service.replay(live.id, {}).id, timeout_s=60)
            assert replay.status == "done", replay.error
    finally:
        console.stop()
    seq, a = store.read_samples(live.id)
    _, b = store.read_samples(replay.id)
    assert set(np.unique(a["emg"])) == {0.2, 0.9}, "the recording spans the level change"
    np.testing.assert_array_equal(b["emg"][seq], a["emg"])
    step = 50.0 * (0.9 - 0.2)
    assert np.max(np.abs(b["alpha_nmm"][seq] - a["alpha_nmm"])) <= 0.01 * step
    assert np.max(np.abs(b["xi_true_nmm"][seq] - a["xi_true_nmm"])) <= 0.01 * step
    assert replay.snapshot["replay"]["source_kind"] == "recording"


def test_a_trip_in_the_source_is_named_in_the_replay(store: TrialStore, console: Console) -> None:
    console.reset()  # a loaded machine may have tripped the module's console already
    time.sleep(1.0)
    with TrialService(store, console, fast_mode="thread", flush_interval_s=0.1) as service:
        rec = service.create({"kind": "recording", "name": "tripped"})
        time.sleep(0.3)
        console.estop("test")
        time.sleep(0.3)
        live = service.stop_recording(rec.id)
        console.reset()
        replay = service.wait(service.replay(live.id, {}).id, timeout_s=60)
    assert replay.status == "done", replay.error
    info = replay.snapshot["replay"]
    trips = [e for e in store.events(live.id) if e["kind"] == "trip"]
    assert trips and info["source_trips"] == len(trips)
    # The e-stop (or, on a loaded machine, a watchdog trip that came first) is named.
    note = next(n for n in info["notes"] if "tripped" in n)
    assert trips[0]["cause"]["cause"] in note, note
    time.sleep(1.5)  # the module's console settles again for the next test


def test_a_recording_of_a_real_emg_device_replays_within_1_percent(store: TrialStore) -> None:
    """BrainFlow's synthetic board: the real library's EMG channels through the console's own
    EMG processing (band-pass, envelope, calibration), a level that moves every tick. The
    replay runs that recorded level; "the step" is the span of the target it produced."""
    from controller.runtime.factory import make_emg

    console = Console(SimulatedHand(), make_emg("brainflow:synthetic"))
    console.start()
    try:
        time.sleep(2.5)  # the stream running and the hand settled
        with TrialService(store, console, fast_mode="thread", flush_interval_s=0.1) as service:

            def record() -> Any:
                rec = service.create({"kind": "recording", "name": "brainflow synthetic"})
                time.sleep(3.0)
                return service.stop_recording(rec.id)

            live = _untripped(store, console, record)
            replay = service.wait(service.replay(live.id, {}).id, timeout_s=60)
            assert replay.status == "done", replay.error
    finally:
        console.stop()
    assert live.snapshot["emg_kind"] == "brainflow"
    seq, a = store.read_samples(live.id)
    _, b = store.read_samples(replay.id)
    assert len(np.unique(a["emg"])) > 100, "a device level, not a few steps"
    np.testing.assert_array_equal(b["emg"][seq], a["emg"])
    step = float(np.ptp(a["alpha_nmm"]))
    assert step > 1.0, "the level moved the target"
    assert np.max(np.abs(b["alpha_nmm"][seq] - a["alpha_nmm"])) <= 0.01 * step
    # A device's level never rests, so the hand is mid-transient at the recording's first
    # sample, a state the recording does not hold (the replay starts settled at the first
    # level, and says so in its notes): the true grip differs at first (measured: 6.8 N·mm of
    # a 17 N·mm span) and the difference decays with the loop's own settling, ~1 s for the
    # paper's design. From then on the replay follows the session within 1 % of the step.
    settled = seq >= 1000
    grip_diff = np.abs(b["xi_true_nmm"][seq] - a["xi_true_nmm"])
    assert np.max(grip_diff[settled]) <= 0.01 * step, np.max(grip_diff[settled])
    assert grip_diff[0] > np.max(grip_diff[settled])  # the start transient is real, and decays
