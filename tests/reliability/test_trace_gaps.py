"""bench.trace_gaps: the loop's late wake-ups read from a kernel trace (synthetic trace)."""

from __future__ import annotations

from pathlib import Path

import pytest

from bench.trace_gaps import classify, gaps, loop_pid, main

LOOP, OTHER = 100, 200


def _switch(t: float, prev: int, nxt: int, nxt_prio: int) -> str:
    cur = {0: "<idle>", LOOP: "python", OTHER: "python"}[prev]
    names = {0: "swapper/1", LOOP: "python", OTHER: "python"}
    return (
        f"          {cur}-{prev}    [001] d..2. {t:.6f}: sched_switch: prev_comm={names[prev]} "
        f"prev_pid={prev} prev_prio=49 prev_state=S ==> next_comm={names[nxt]} next_pid={nxt} "
        f"next_prio={nxt_prio}"
    )


def _trace() -> list[str]:
    """A loop ticking every 1 ms; at 10 ms a 4 ms gap behind OTHER, at 20 ms a 3 ms gap with
    the CPU idle, at 30 ms a tick in which the loop itself runs 2.5 ms."""
    lines: list[str] = []
    t = 0.0
    while t < 0.040:
        lines.append(_switch(t, 0, LOOP, 49))  # woken: in
        if abs(t - 0.030) < 1e-9:
            t += 0.0025  # runs long
        lines.append(_switch(t + 0.0001, LOOP, 0, 120))  # sleeps: out
        if abs(t - 0.010) < 1e-9:
            lines.append(_switch(t + 0.0002, 0, OTHER, 120))
            lines.append(_switch(t + 0.0040, OTHER, 0, 120))
            t += 0.004
        elif abs(t - 0.020) < 1e-9:
            t += 0.003
        else:
            t += 0.001
    return lines


def test_the_gaps_and_what_held_the_loop_off() -> None:
    lines = _trace()
    assert loop_pid(lines) == LOOP
    found = gaps(lines, LOOP, 1.9e-3)
    assert [round(g * 1e3, 1) for g, _, _ in found] == [4.0, 3.5, 3.0]
    kinds = {round(g * 1e3, 1): classify(lines[a : b + 1], LOOP) for g, a, b in found}
    assert kinds == {4.0: f"behind python-{OTHER}", 3.0: "idle CPU woke late", 3.5: "loop ran long"}


def test_the_command_line(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    trace = tmp_path / "loop.trace"
    trace.write_text("\n".join(_trace()) + "\n")
    assert main([str(trace), "--show", "1"]) == 0
    out = capsys.readouterr().out
    assert f"loop thread {LOOP}: 3 gaps > 1.9 ms" in out and "behind python" in out
    assert "== 4.000 ms" in out
    with pytest.raises(SystemExit):
        main([str(tmp_path / "missing.trace")])
    (tmp_path / "none.trace").write_text("nothing here\n")
    assert main([str(tmp_path / "none.trace")]) == 1
