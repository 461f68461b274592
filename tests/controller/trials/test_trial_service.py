"""The trial service: fast trials equal the simulator, live trials record every loop sample."""

from __future__ import annotations

import io
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from pydantic import ValidationError

from controller.devices.emg.slider import SliderEmg
from controller.devices.simulated import SimulatedHand
from controller.runtime.console import Console
from controller.sim import PRESETS, SAMPLE_COLUMNS, read_csv, samples_to_csv_text, simulate
from controller.trials.service import (
    TrialConflict,
    TrialNotFound,
    TrialRequestError,
    TrialService,
    run_fast_inline,
)
from controller.trials.store import TrialStore


@pytest.fixture
def store(tmp_path: Path) -> Iterator[TrialStore]:
    s = TrialStore(tmp_path / "data")
    yield s
    s.close()


@pytest.fixture(scope="module")
def console() -> Iterator[Console]:
    """A running console: simulated hand on a sponge, slider EMG, 1 kHz."""
    c = Console(SimulatedHand(), SliderEmg())
    c.start()
    yield c
    c.stop()


def _paper_doc(**changes: object) -> dict:
    doc = {**PRESETS["paper-grasp"], "seed": 11, **changes}
    return doc


def test_fast_trial_samples_equal_the_simulator(store: TrialStore) -> None:
    doc = _paper_doc()
    with TrialService(store, None, fast_mode="thread") as service:
        record = service.create(doc)
        assert record.status in ("queued", "running", "done") and record.pace == "fast"
        done = service.wait(record.id, timeout_s=60)
        assert done.status == "done", done.error
        expected = simulate(doc).columns
        seq, cols = store.read_samples(record.id)
        assert seq.tolist() == list(range(10_000))
        for name in SAMPLE_COLUMNS:
            np.testing.assert_array_equal(cols[name], expected[name])
        csv_text = "".join(service.samples_csv(record.id, chunk=3000))
        assert csv_text == samples_to_csv_text(expected, names=SAMPLE_COLUMNS)
        # Metrics: four segments; with the exact model the true grip reaches the target.
        metrics = done.metrics
        assert metrics is not None and metrics["summary"]["n_segments"] == 4
        for seg in metrics["segments"]:
            assert abs(seg["steady_state_error_nmm"]) < 0.01 * abs(seg["target_grip_nmm"])
        assert [round(s["target_grip_nmm"], 6) for s in metrics["segments"]] == [
            100.0, 130.0, 150.0, 110.0
        ]  # fmt: skip
        snap = done.snapshot
        assert snap is not None and snap["seed"] == 11 and snap["hand_kind"] == "sim"
        assert snap["software_version"] and snap["design"]["F_eps"]
        assert snap["plant"]["contact"]["stiffness_nmm_per_rad"] == 300.0


def test_fast_trials_in_a_worker_process(store: TrialStore) -> None:
    """One spawned worker: a trial runs to ``done``; stopping mid-trial interrupts the next."""
    doc = _paper_doc(duration_s=2.0, name="proc")
    service = TrialService(store, None, fast_mode="process")
    service.start()
    try:
        record = service.create(doc)
        done = service.wait(record.id, timeout_s=120)
        assert done.status == "done", done.error
        assert done.n_samples == 2000 and done.progress == 100.0
        _, cols = store.read_samples(record.id)
        np.testing.assert_array_equal(cols["xi_hat_nmm"], simulate(doc).columns["xi_hat_nmm"])

        long = service.create(_paper_doc(duration_s=600.0))
        deadline = time.monotonic() + 60
        while store.get_trial(long.id).status == "queued" and time.monotonic() < deadline:
            time.sleep(0.02)
        service.fast.stop(timeout_s=0.1)  # a 600 s trial cannot finish in 0.1 s
    finally:
        service.stop()
    rec = store.get_trial(long.id)
    assert rec.status == "interrupted" and "stopped" in (rec.error or "")
    assert rec.n_samples < 600_000
    assert store.integrity_check() == "ok"


def test_inline_fast_run_and_json_export(store: TrialStore) -> None:
    record = run_fast_inline(store, _paper_doc(duration_s=0.5))
    assert record.status == "done" and record.n_samples == 500
    service = TrialService(store, None, fast_mode="thread")
    import json

    body = json.loads("".join(service.samples_json(record.id, chunk=128)))
    assert body["n"] == 500 and body["columns"] == list(SAMPLE_COLUMNS)
    assert body["seq"] == list(range(500))
    _, cols = store.read_samples(record.id)
    assert body["theta_rad"] == cols["theta_rad"].tolist()
    with pytest.raises(TrialRequestError, match="pace"):
        run_fast_inline(store, _paper_doc(pace="realtime"))


def test_bad_requests(store: TrialStore) -> None:
    with TrialService(store, None, fast_mode="thread") as service:
        with pytest.raises(ValidationError, match="duration_s"):
            service.create({"duration_s": -1})
        with pytest.raises(ValidationError, match="bogus"):
            service.create({"duration_s": 1, "bogus": 1})
        with pytest.raises(ValidationError, match="name"):
            service.create({"kind": "recording", "name": 5})
        with pytest.raises(TrialConflict, match="live"):
            service.create({"duration_s": 1, "pace": "realtime"})
        with pytest.raises(TrialNotFound):
            service.get("nope")
        with pytest.raises(TrialNotFound):
            service.samples_csv("nope")
        with pytest.raises(TrialRequestError, match="status"):
            service.list_trials(status="finished")
        assert store.list_trials() == []  # nothing half-created


def test_realtime_trial_records_every_loop_sample(store: TrialStore, console: Console) -> None:
    console.set_emg_level(0.3)
    with TrialService(store, console, fast_mode="thread", flush_interval_s=0.1) as service:
        doc = {
            "duration_s": 1.5,
            "pace": "realtime",
            "name": "rt",
            "emg": {"kind": "steps", "steps": [[0.0, 0.0], [0.5, 1.0]]},
        }
        record = service.create(doc)
        with pytest.raises(TrialConflict, match="running"):
            service.create(doc)
        with pytest.raises(TrialConflict, match="running"):
            service.create({"kind": "recording"})
        marker = service.add_marker(record.id, "mid")
        with pytest.raises(TrialConflict):
            service.delete(record.id)
        done = service.wait(record.id, timeout_s=30)
        assert done.status == "done", done.error
        seq, cols = store.read_samples(record.id)
        assert seq.tolist() == list(range(1500))  # every loop sample, contiguous
        np.testing.assert_allclose(cols["t_s"], seq / 1000.0, atol=1e-9)
        emg = cols["emg"]
        assert emg[0] == 0.0 and emg[-1] == 1.0
        first_high = int(np.argmax(emg == 1.0))
        assert 500 <= first_high <= 540  # the step lands within the driver's poll period
        assert np.all(emg[first_high:] == 1.0) and np.all(emg[:first_high] == 0.0)
        assert done.metrics is not None and done.metrics["summary"]["n_segments"] == 2
        assert done.snapshot is not None and done.snapshot["live"]["gaps"] == 0
        assert done.snapshot["hand_kind"] == "sim"
        markers = store.markers(record.id)
        assert markers == [{"t_s": marker["t_s"], "seq": marker["seq"], "label": "mid"}]
        assert 0 <= marker["seq"] < 1500
        slider = console.emg
        assert isinstance(slider, SliderEmg)
        assert slider.level == pytest.approx(0.3)  # the operator's level is restored
    console.set_emg_level(0.0)


def test_abort_and_recording(store: TrialStore, console: Console) -> None:
    with TrialService(store, console, fast_mode="thread", flush_interval_s=0.1) as service:
        rt = service.create({"duration_s": 60, "pace": "realtime"})
        aborted = service.abort(rt.id)
        assert aborted.status == "aborted" and aborted.error == "aborted by the operator"
        seq, _ = store.read_samples(rt.id)
        assert seq.tolist() == list(range(len(seq)))
        with pytest.raises(TrialConflict, match="already aborted"):
            service.abort(rt.id)

        rec = service.create({"kind": "recording", "name": "session"})
        assert rec.kind == "recording" and rec.status in ("queued", "running")
        console.set_emg_level(0.8)
        service.wait(rec.id, timeout_s=0.6)
        with pytest.raises(TrialConflict, match="not a recording"):
            service.stop_recording(rt.id)
        stopped = service.stop_recording(rec.id)
        assert stopped.status == "done" and stopped.n_samples > 0
        seq, _ = store.read_samples(rec.id)
        assert seq.tolist() == list(range(len(seq)))
        assert stopped.metrics is not None
        service.delete(rec.id)
        with pytest.raises(TrialNotFound):
            service.get(rec.id)
    console.set_emg_level(0.0)


def test_stop_interrupts_live_trials(store: TrialStore, console: Console) -> None:
    service = TrialService(store, console, fast_mode="thread", flush_interval_s=0.1)
    service.start()
    rec = service.create({"kind": "recording"})
    service.wait(rec.id, timeout_s=0.3)
    service.stop()
    after = store.get_trial(rec.id)
    assert after.status == "interrupted" and after.n_samples > 0
    _, cols = store.read_samples(rec.id)
    csv = "".join(TrialService(store, None)._csv_chunks(rec.id, 1000))
    back = read_csv(io.StringIO(csv))
    np.testing.assert_array_equal(back["alpha_nmm"], np.asarray(cols["alpha_nmm"], dtype=float))


class _StillLink:
    """A live link over a ring that the test fills by hand (no loop thread)."""

    def __init__(self, capacity: int = 100) -> None:
        from controller.runtime.telemetry import TelemetryRing

        self.ring = TelemetryRing(SAMPLE_COLUMNS, capacity)
        self.rate_hz = 1000.0
        self.levels: list[float] = []
        self.emg_settable = True

    def append(self, n: int) -> None:
        for _ in range(n):
            seq = self.ring.next_seq
            self.ring.append(np.array([seq / 1000.0, 0.5, -125.0, -1.0, -1.0, 0.3, 5.0, 0.1]))

    def set_emg(self, level: float) -> None:
        self.levels.append(level)

    def emg_level(self) -> float:
        return 0.0

    def subscribe(self, listener: object) -> object:
        return lambda: None


def test_a_stalled_loop_fails_the_trial(store: TrialStore) -> None:
    from controller.trials.live import LiveRun
    from controller.trials.writer import SampleWriter

    link = _StillLink()
    writer = SampleWriter(store, flush_interval_s=0.05)
    writer.start()
    tid = store.create_trial({}, pace="realtime")
    run = LiveRun(store, writer, link, tid, steps=[(0.0, 0.7)], duration_s=5.0,  # type: ignore[arg-type]
                  protocol={}, stall_s=0.2)  # fmt: skip
    run.start()
    assert run.join(10.0)
    writer.stop()
    rec = store.get_trial(tid)
    assert rec.status == "failed" and "no samples for 0.2 s" in (rec.error or "")
    assert link.levels == [0.7, 0.0]  # the script's first level, then the operator's again


def test_a_ring_overrun_is_recorded_as_a_gap(store: TrialStore) -> None:
    from controller.trials.live import LiveRun
    from controller.trials.writer import SampleWriter

    link = _StillLink(capacity=100)
    writer = SampleWriter(store, flush_interval_s=0.05)
    writer.start()
    tid = store.create_trial({}, pace="realtime", status="running")
    run = LiveRun(store, writer, link, tid, steps=None, duration_s=None,  # type: ignore[arg-type]
                  protocol={})  # fmt: skip
    run.seq_start = 0
    link.append(250)  # the recorder fell 150 samples behind a 100-sample ring
    assert run._forward(0) == 250
    assert writer.flush(5.0)
    writer.stop()
    seq, cols = store.read_samples(tid)
    assert seq.tolist() == list(range(151, 250))  # the ring keeps capacity - 1 safe samples
    np.testing.assert_allclose(cols["t_s"], seq / 1000.0)
    (gap,) = store.events(tid)
    assert gap["kind"] == "gap" and gap["cause"]["dropped"] == 151
    assert gap["cause"]["from_seq"] == 0 and gap["cause"]["to_seq"] == 151


def test_a_queued_fast_trial_aborted_never_runs(store: TrialStore) -> None:
    from controller.trials.fast_worker import execute_fast_trial

    doc = _paper_doc(duration_s=1.0)
    tid = store.create_trial(doc, pace="fast")
    assert store.finish_trial(tid, "aborted", error="aborted by the operator")
    # The worker picks it up afterwards: it must neither run it nor resurrect its status.
    assert execute_fast_trial(str(store.data_dir), tid, doc) == 0
    rec = store.get_trial(tid)
    assert rec.status == "aborted" and rec.n_samples == 0 and rec.started_at is None
