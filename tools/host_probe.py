"""The machine's own wake-up latency, with no allocator in it: a small cyclictest.

One process per CPU, pinned to it and under SCHED_FIFO 90 where permitted (above anything the loop runs), sleeps to
the end of each 1 ms period and notes how late it woke, for a given time. Nothing of the product runs in it, so what
it sees is the machine's: on a virtual machine, mostly the host running something else on the vCPU (the guest's
clock goes on, the guest does not); on bare metal, the kernel's longest non-preemptible sections and the CPUs' idle
states. A loop step slower than the probe's worst stall is the loop's; one that a stall covered half of is mostly
the machine's.

``python tools/host_probe.py --duration 20`` prints each CPU's p50/p99/p99.9/max and its stalls (wake-ups 1 ms or
more late); ``tools/bench_loop.py --probe-host`` runs it beside each flight and says how many of the flight's slow
steps were at least half in a stall. rt-tests' ``cyclictest -m -S -p 90 -i 1000 -D 20 -q --laptop`` measures the
same in C (without ``--laptop`` it also holds the CPUs out of their idle states, as ``--cpu-latency-us 0`` does).
"""
from __future__ import annotations

import argparse
import json
import os
import select
import signal
import subprocess
import sys
import time
from pathlib import Path

import mpca.schemas  # noqa: F401  (first: one BLAS thread, before numpy loads)
import numpy as np
from mpca.service import realtime

PERIOD_S = 1e-3
PRIORITY = 90
STALL_S = 1e-3   # a wake-up this late or later is noted with its time
READY = "ready"   # a worker's first line: set up, measuring from now


class Stopped(Exception):
    """SIGTERM: the probe stops early and reports what it measured."""


def sleep_and_measure(duration_s: float, period_s: float = PERIOD_S) -> tuple[np.ndarray, np.ndarray]:
    """Sleep to the end of each period for ``duration_s`` (or until :class:`Stopped`): each period's end and how late
    the wake-up came after it (``time.perf_counter`` s, CLOCK_MONOTONIC on Linux: the same clock in every process).
    The schedule is absolute, as cyclictest's: after a stall the overdue periods wake at once, each less late."""
    count = max(1, int(duration_s / period_s))
    due, late = np.empty(count), np.empty(count)
    deadline = time.perf_counter() + period_s
    k = 0
    try:
        while k < count:
            time.sleep(max(0.0, deadline - time.perf_counter()))
            due[k], late[k] = deadline, time.perf_counter() - deadline
            deadline += period_s
            k += 1
    except Stopped:
        pass
    return due[:k], late[:k]


def summary(cpu: int, due: np.ndarray, late: np.ndarray, warnings: list[str]) -> dict:
    """One CPU's wake-up latencies (ms) and its stalls: ``[start s, ms late]`` of each run of wake-ups at least
    ``STALL_S`` late (a stall's overdue periods are one stall, at its worst)."""
    stalls: list[list[float]] = []
    for k in np.flatnonzero(late >= STALL_S):
        start, ms = float(due[k]), float(late[k]) * 1e3
        if stalls and start <= stalls[-1][0] + stalls[-1][1] * 1e-3:
            stalls[-1][1] = max(stalls[-1][1], ms)   # an overdue period of the same stall
        else:
            stalls.append([start, ms])
    ms = late * 1e3 if late.size else np.zeros(1)   # stopped before its first period: nothing late
    return {"cpu": cpu, "periods": int(late.size), "warnings": warnings,
            "p50_ms": float(np.percentile(ms, 50)), "p99_ms": float(np.percentile(ms, 99)),
            "p999_ms": float(np.percentile(ms, 99.9)), "max_ms": float(ms.max()),
            "over_2ms": int(np.sum(ms >= 2.0)), "over_5ms": int(np.sum(ms >= 5.0)), "stalls": stalls}


def overlapping(steps: list[tuple[float, float]], stalls: list[list[float]]) -> list[bool]:
    """For each step ``(sent s, latency s)``, whether a stall ``[due s, ms late]`` of any CPU covered at least half
    of it: the probe, above everything else, could not run from the wake-up's due time for ``ms`` (at least: the
    stall may have begun up to a period sooner)."""
    return [any(min(sent + latency, due + ms * 1e-3) - max(sent, due) >= latency / 2 for due, ms in stalls)
            for sent, latency in steps]


def start(duration_s: float, cpus: list[int], priority: int = PRIORITY,
          timeout_s: float = 30.0) -> list[subprocess.Popen]:
    """One probe process per CPU, for ``duration_s`` (they stop by themselves), returned once each has set up (its
    imports and ``mlockall``, at its priority, would otherwise hold up what it is meant to watch); :func:`collect`
    reads them."""
    probes = [subprocess.Popen([sys.executable, __file__, "--duration", str(duration_s), "--worker", str(cpu),
                                "--rt-priority", str(priority)], stdout=subprocess.PIPE, text=True) for cpu in cpus]
    for probe in probes:
        ready, _, _ = select.select([probe.stdout], [], [], timeout_s)
        if not ready or probe.stdout.readline().strip() != READY:
            for each in probes:
                each.kill()
                each.wait()
            raise RuntimeError(f"host probe (pid {probe.pid}) did not start within {timeout_s:g} s")
    return probes


def collect(probes: list[subprocess.Popen], stop: bool = False, timeout_s: float = 30.0) -> list[dict]:
    """Each probe's :func:`summary`, once it has ended (``stop``: stopped now, by its pid; killed if it has not
    answered within ``timeout_s``)."""
    results = []
    for probe in probes if stop else ():
        probe.terminate()
    for probe in probes:
        try:
            out, _ = probe.communicate(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            probe.kill()
            out, _ = probe.communicate()
        if probe.returncode != 0 or not out:
            raise RuntimeError(f"host probe (pid {probe.pid}) failed with exit status {probe.returncode}")
        results.append(json.loads(out))
    return results


def _stop(signum, frame):
    raise Stopped


def _worker(cpu: int, duration_s: float, priority: int) -> None:
    warnings = realtime.apply(argparse.Namespace(sched_slice_us=0, rt_priority=priority, cpu=str(cpu),
                                                 lock_memory=True, cpu_latency_us=None))
    signal.signal(signal.SIGTERM, _stop)
    print(READY, flush=True)
    due, late = sleep_and_measure(duration_s)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)   # measured: a late stop no longer cuts the report short
    print(json.dumps(summary(cpu, due, late, warnings)))


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter, epilog=__doc__)
    parser.add_argument("--duration", type=float, default=20.0, help="s (default: %(default)s)")
    parser.add_argument("--cpus", default=None, metavar="LIST",
                        help="CPUs to probe, e.g. 0,1 (default: every CPU this process may use)")
    parser.add_argument("--rt-priority", type=int, default=PRIORITY, metavar="N",
                        help="SCHED_FIFO priority of each probe; a warning where not permitted (default: %(default)s)")
    parser.add_argument("--worker", type=int, default=None, metavar="CPU", help=argparse.SUPPRESS)
    parser.add_argument("--json", metavar="FILE", help="write the results as JSON")
    args = parser.parse_args(argv)
    if args.duration <= 0:
        parser.error("--duration must be > 0")
    if args.worker is not None:
        _worker(args.worker, args.duration, args.rt_priority)
        return 0
    try:
        cpus = sorted(realtime.parse_cpus(args.cpus)) if args.cpus else sorted(os.sched_getaffinity(0))
    except ValueError as err:
        parser.error(str(err))
    results = collect(start(args.duration, cpus, args.rt_priority), timeout_s=args.duration + 30.0)
    print(f"wake-up latency of a 1 ms sleeper per CPU, {args.duration:g} s, SCHED_FIFO {args.rt_priority}")
    print(f"{'cpu':>4} {'periods':>8} {'p50 ms':>7} {'p99 ms':>7} {'p99.9':>7} {'max ms':>7} {'>=2ms':>6} {'>=5ms':>6}"
          "  stalls")
    for r in results:
        print(f"{r['cpu']:>4} {r['periods']:>8} " + " ".join(f"{r[k]:>7.3f}" for k in ("p50_ms", "p99_ms", "p999_ms",
                                                                                      "max_ms"))
              + f" {r['over_2ms']:>6} {r['over_5ms']:>6}  {len(r['stalls'])}"
              + "".join(f"\n     warning: {w}" for w in r["warnings"]))
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
