"""What ran on the loop's CPU when the loop woke late: a reading of a kernel (ftrace) trace.

``python -m bench.trace_gaps TRACE [--gap-ms 1.9] [--show 8]`` reads a text trace of the
loop's CPU and prints every gap of more than ``--gap-ms`` between two consecutive switch-outs
of the loop thread (it switches out once per tick, so a gap of ``k`` ms is ``k - 1`` missed
deadlines), with the events in between: another task running there (and in the kernel: the
``N`` flag, "need resched", with no switch), interrupts, or nothing at all (the virtual CPU did
not run: the host's doing). The loop thread is found as the task at SCHED_FIFO 50 (kernel
``prio=49``) switched in most often; ``--pid`` names it instead.

The trace (root; CPU 1 here, ``tracing_cpumask`` is a hex mask)::

    T=/sys/kernel/tracing; mount -t tracefs nodev $T 2>/dev/null
    echo 2 > $T/tracing_cpumask; echo 262144 > $T/buffer_size_kb
    for e in sched/sched_switch sched/sched_wakeup sched/sched_waking irq/irq_handler_entry \\
        irq/irq_handler_exit irq/softirq_entry irq/softirq_exit; do
      echo 1 > $T/events/$e/enable; done
    echo 1 > $T/tracing_on; python -m bench.soak --seconds 40 --bare-s 10
    echo 0 > $T/tracing_on; cat $T/trace > /tmp/loop.trace; echo 0 > $T/events/enable

Not a ``run()`` module: ``python -m bench`` does not run it.
"""

from __future__ import annotations

import argparse
import collections
import itertools
import re
import sys
from collections.abc import Sequence

EVENT = re.compile(
    r"^\s*(?P<task>.+?)-(?P<pid>\d+)\s+\[\d+\]\s+\S+\s+(?P<t>\d+\.\d+): (?P<ev>\w+):"
)
SWITCH = re.compile(
    r"prev_comm=.+? prev_pid=(?P<prev>\d+) prev_prio=\d+ prev_state=(?P<state>\S+) ==> "
    r"next_comm=.+? next_pid=(?P<next>\d+) next_prio=(?P<prio>\d+)"
)
LOOP_PRIO = "49"
"""Kernel ``prio`` of a SCHED_FIFO 50 task (99 - 50), the loop's default priority."""


def loop_pid(lines: Sequence[str]) -> int | None:
    """The SCHED_FIFO 50 task switched in most often, or ``None``."""
    counts: collections.Counter[int] = collections.Counter()
    for line in lines:
        if "sched_switch:" in line:
            m = SWITCH.search(line)
            if m and m.group("prio") == LOOP_PRIO:
                counts[int(m.group("next"))] += 1
    return counts.most_common(1)[0][0] if counts else None


def gaps(lines: Sequence[str], pid: int, gap_s: float) -> list[tuple[float, int, int]]:
    """``(gap s, first line, last line)`` between the loop's switch-outs longer than ``gap_s``,
    longest first."""
    outs: list[tuple[float, int]] = []
    for i, line in enumerate(lines):
        if "sched_switch:" not in line:
            continue
        m, e = SWITCH.search(line), EVENT.match(line)
        if m and e and int(m.group("prev")) == pid:
            outs.append((float(e.group("t")), i))
    found = [(b[0] - a[0], a[1], b[1]) for a, b in itertools.pairwise(outs) if b[0] - a[0] > gap_s]
    return sorted(found, reverse=True)


def classify(lines: Sequence[str], pid: int) -> str:
    """One gap's lines (from the loop's switch-out to the next): what held the loop off.

    ``behind TASK``: another task was switched in while the loop was off the CPU and the loop
    was switched in only after it (the longest such task named); ``idle CPU woke late``: only
    the idle task ran, so the CPU (its idle state, or the host not running it) woke late;
    ``loop ran long``: the loop was back on time but then ran for most of the gap itself (or
    the host took the CPU from under it)."""
    times: list[tuple[float, int]] = []  # (t, next pid) of every switch in the gap
    for line in lines:
        m, e = SWITCH.search(line), EVENT.match(line)
        if m and e and "sched_switch:" in line:
            times.append((float(e.group("t")), int(m.group("next"))))
    if not times:
        return "no events"
    t0 = times[0][0]
    back = next((t for t, nxt in times if nxt == pid), times[-1][0])
    ran: collections.Counter[str] = collections.Counter()
    names = {int(m.group("next")): m.group(0) for m in map(SWITCH.search, lines) if m}
    for (t, nxt), (t_next, _) in itertools.pairwise(times):
        if t >= back:
            break
        if nxt not in (0, pid):
            comm = re.search(r"next_comm=(.+?) next_pid", names.get(nxt, ""))
            ran[f"{comm.group(1) if comm else '?'}-{nxt}"] += t_next - t
    off_s, on_s = back - t0, times[-1][0] - back
    if on_s > off_s:
        return "loop ran long"
    if ran:
        return f"behind {ran.most_common(1)[0][0]}"
    return "idle CPU woke late"


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m bench.trace_gaps", description=__doc__.split("\n")[0]
    )
    parser.add_argument("trace", help="text trace (cat /sys/kernel/tracing/trace)")
    parser.add_argument("--gap-ms", type=float, default=1.9, help="report longer gaps (1.9)")
    parser.add_argument("--show", type=int, default=8, help="gaps printed in full (8)")
    parser.add_argument("--pid", type=int, default=None, help="the loop thread's pid")
    args = parser.parse_args(argv)
    try:
        with open(args.trace, errors="replace") as f:
            lines = f.read().splitlines()
    except OSError as exc:
        parser.error(f"cannot read {args.trace}: {exc.strerror or exc}")
    pid = args.pid if args.pid is not None else loop_pid(lines)
    if pid is None:
        print("no SCHED_FIFO 50 task in the trace: pass --pid", file=sys.stderr)
        return 1
    found = gaps(lines, pid, args.gap_ms / 1e3)
    print(f"loop thread {pid}: {len(found)} gaps > {args.gap_ms:g} ms")
    kinds = [classify(lines[first : last + 1], pid) for _, first, last in found]
    summary = collections.Counter(k.split("-")[0] for k in kinds)
    for kind, n in summary.most_common():
        print(f"  {n:4d}  {kind}")
    own = re.compile(rf"sched_wak(ing|eup): comm=\S+ pid={pid} ")
    for (gap_s, first, last), kind in list(zip(found, kinds, strict=True))[: args.show]:
        print(f"== {gap_s * 1e3:.3f} ms: {kind}")
        shown = [line for line in lines[first : last + 1] if not own.search(line)]
        if len(shown) > 50:
            shown = [*shown[:25], "   ...", *shown[-20:]]
        print("\n".join(line.rstrip()[:200] for line in shown))
    return 0


if __name__ == "__main__":
    sys.exit(main())
