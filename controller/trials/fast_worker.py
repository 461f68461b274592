"""What runs inside the fast-trial worker process: one trial from document to stored result.

:func:`execute_fast_trial` runs ``controller.sim.simulate`` and writes the samples and
metrics straight into the store, then marks the trial ``done``; the server process only
handles errors (:mod:`controller.trials.fast_runner`). It also runs inline, from the CLI.
"""

from __future__ import annotations

import logging
import os
from collections.abc import Mapping
from multiprocessing.connection import Connection
from typing import Any

from controller.identify.trial import trust_metrics
from controller.trials.metrics import compute_metrics
from controller.trials.store import STORED_COLUMNS, TrialStore

log = logging.getLogger(__name__)

WRITE_CHUNK = 20_000
"""Rows per transaction when a fast trial writes its samples (keeps the write lock short)."""


def execute_fast_trial(data_dir: str, trial_id: str, document: Mapping[str, Any]) -> int:
    """Simulate the trial, store its samples and metrics, mark it ``done``; return the rows.

    Runs in a worker process (or inline from the CLI). Stops writing when the trial was
    aborted meanwhile (another process set its final status).
    """
    from controller.sim import Scenario, simulate

    store = TrialStore(data_dir, recover=False)
    try:
        scenario = Scenario.model_validate(dict(document))
        if not store.mark_running(trial_id):
            log.info("trial %s was %s before it ran", trial_id, store.get_trial(trial_id).status)
            return 0
        source = _replay_source(store, scenario)
        levels = None if source is None else source[2]
        result = simulate(scenario, emg_levels=levels)
        columns = result.columns
        n = len(columns["t_s"])
        store.update_trial(trial_id, progress=50.0)
        conn = store.open_sample_connection()
        try:
            for start in range(0, n, WRITE_CHUNK):
                if store.get_trial(trial_id).status != "running":
                    log.info("trial %s no longer running; stopped writing its samples", trial_id)
                    store.recount(trial_id)
                    return start
                chunk = {c: columns[c][start : start + WRITE_CHUNK] for c in STORED_COLUMNS}
                store.insert_samples(trial_id, start, chunk, conn=conn)
                store.update_trial(trial_id, progress=50.0 + 45.0 * min(n, start + WRITE_CHUNK) / n)
        finally:
            conn.close()
        metrics = compute_metrics(document, columns)
        metrics["trust"] = trust_metrics(columns, None, document)
        if source is not None:
            from controller.trials.replay import compare

            src_id, (seq, src_cols), _ = source
            metrics["replay"] = {
                "source_id": src_id,
                **compare(store.get_trial(src_id).metrics, metrics, seq, src_cols, columns),
            }
        if not store.finish_trial(trial_id, "done", metrics=metrics):
            store.recount(trial_id)  # aborted while the last chunk was written
        return n
    finally:
        store.close()


def _replay_source(store: TrialStore, scenario: Any) -> tuple[str, Any, Any] | None:
    """For a replay (an EMG trace naming a stored trial): ``(source id, (seq, columns),
    per-tick levels)`` read from the store; ``None`` for any other trial. A source deleted
    meanwhile fails the trial with that reason."""
    from controller.sim.scenario import EmgTraceSpec
    from controller.trials.replay import trace_levels
    from controller.trials.store import TrialNotFound

    emg = scenario.emg
    if not isinstance(emg, EmgTraceSpec) or emg.trial_id is None:
        return None
    try:
        store.get_trial(emg.trial_id)
    except TrialNotFound:
        raise RuntimeError(
            f"the source trial {emg.trial_id} was deleted before the replay ran"
        ) from None
    seq, cols = store.read_samples(emg.trial_id)
    return emg.trial_id, (seq, cols), trace_levels(seq, cols["emg"], scenario.n_samples)


def warm_up_worker() -> None:
    """Import and compile the simulator in a fresh worker (numba's cache makes it quick)."""
    from controller.sim.simulate import warm_up

    warm_up()


_parent_link: Connection | None = None
"""The worker's end of the pipe to its runner, open for the worker's whole life: the
runner sees it close (end of file) when the worker exits, however it exits."""


def report_pid(link: Connection) -> None:
    """The worker's initializer: send our pid to the runner and keep the pipe open."""
    global _parent_link
    _parent_link = link
    link.send(os.getpid())
