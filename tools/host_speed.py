"""How fast the machine runs a thread that sleeps as the loop does, against one that has been busy: a speed probe.

A fixed piece of pure-Python work (``CHUNK_ADDS`` additions, a few microseconds, in the first-level caches after its
first run) is timed in two ways on one thread (pinned with ``--cpu``): right after each sleep of one loop period (20 ms asleep, then
``--work-ms`` of chunks, as a 50 Hz step does), and on a thread kept busy for ``--busy-s`` without a sleep (its
second half is reported, the time it first came within 10 % of that speed too). Nothing of the product runs in it.

On bare metal with a fixed clock both give the same time per chunk. On a virtual machine the host decides: a vCPU
that sleeps most of the time may be given a slower clock or a shared core, and get the fast one only after it has
been busy for a while; the ratio says by how much every stage of a real-time step is slowed, whatever the code. The
same shows in ``tools/bench_loop.py``: the allocator's stages cost more in the real-time flight than in the lockstep
one, where the demands come back to back.

``python tools/host_speed.py`` prints both, in µs per chunk (p50 of the periods or slices), and their ratio;
``--json FILE`` writes them.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time

import numpy as np

CHUNK_ADDS = 300
PERIOD_S = 0.02
SLICE_CHUNKS = 20   # the busy thread's speed is read over slices of this many chunks
NEAR = 1.10   # "as fast": within 10 % of the busy thread's settled speed


def chunk() -> int:
    total = 0
    for i in range(CHUNK_ADDS):
        total += i
    return total


def after_sleep(periods: int, work_s: float, sleep_s: float = PERIOD_S) -> np.ndarray:
    """µs per chunk in each of ``periods`` bursts of ``work_s``, each right after a sleep of ``sleep_s``."""
    speeds = np.empty(periods)
    for k in range(periods):
        time.sleep(sleep_s)
        count, start = 0, time.perf_counter()
        end = start + work_s
        while True:   # at least one chunk, however late the thread runs
            chunk()
            count += 1
            now = time.perf_counter()
            if now >= end:
                break
        speeds[k] = (now - start) / count * 1e6
    return speeds


def busy(duration_s: float) -> tuple[np.ndarray, np.ndarray]:
    """(start s from the first slice, µs per chunk) of each slice of a thread busy for ``duration_s``."""
    starts, speeds = [], []
    origin = time.perf_counter()
    while True:
        start = time.perf_counter()
        for _ in range(SLICE_CHUNKS):
            chunk()
        end = time.perf_counter()
        starts.append(start - origin)
        speeds.append((end - start) / SLICE_CHUNKS * 1e6)
        if end - origin >= duration_s:
            return np.array(starts), np.array(speeds)


def measure(periods: int = 150, work_s: float = 1e-3, busy_s: float = 3.0) -> dict:
    """Both speeds and their ratio (the sleeping thread first, then a pause, then the busy one)."""
    sleeping = after_sleep(periods, work_s)
    time.sleep(0.3)
    starts, speeds = busy(busy_s)
    second_half = speeds[starts >= busy_s / 2]
    settled = float(np.median(second_half)) if second_half.size else float(speeds[-1])
    near = np.flatnonzero(speeds <= NEAR * settled)
    return {"after_sleep_us_per_chunk": float(np.median(sleeping)),
            "after_sleep_p90_us_per_chunk": float(np.percentile(sleeping, 90)),
            "busy_us_per_chunk": settled,
            "busy_p10_us_per_chunk": float(np.percentile(speeds, 10)),
            "busy_first_slice_us_per_chunk": float(speeds[0]),
            "busy_near_settled_after_s": float(starts[near[0]]) if near.size else None,
            "slowdown_after_sleep": float(np.median(sleeping)) / settled,
            "periods": periods, "work_ms": work_s * 1e3, "sleep_ms": PERIOD_S * 1e3, "busy_s": busy_s,
            "chunk_adds": CHUNK_ADDS}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter, epilog=__doc__)
    parser.add_argument("--periods", type=int, default=150, help="20 ms sleeps, each followed by work "
                                                                 "(default: %(default)s)")
    parser.add_argument("--work-ms", type=float, default=1.0, help="work after each sleep, ms (default: %(default)s)")
    parser.add_argument("--busy-s", type=float, default=3.0, help="the busy thread's time, s (default: %(default)s)")
    parser.add_argument("--cpu", type=int, default=None, help="pin to this CPU (default: not pinned)")
    parser.add_argument("--json", metavar="FILE", help="write the result as JSON")
    args = parser.parse_args(argv)
    if args.periods < 1 or args.work_ms <= 0 or args.busy_s <= 0:
        parser.error("--periods must be >= 1, --work-ms and --busy-s > 0")
    if args.cpu is not None:
        try:
            os.sched_setaffinity(0, {args.cpu})
        except (OSError, ValueError) as err:
            parser.error(f"--cpu {args.cpu}: {err}")
    result = measure(args.periods, args.work_ms * 1e-3, args.busy_s) | {"cpu": args.cpu}
    near = result["busy_near_settled_after_s"]
    print(f"after a 20 ms sleep: {result['after_sleep_us_per_chunk']:.2f} us per chunk (p50 of {args.periods} "
          f"periods of {args.work_ms:g} ms; p90 {result['after_sleep_p90_us_per_chunk']:.2f})")
    print(f"busy: {result['busy_us_per_chunk']:.2f} us per chunk (p50 of the second half of {args.busy_s:g} s, "
          f"p10 {result['busy_p10_us_per_chunk']:.2f}; first slice "
          f"{result['busy_first_slice_us_per_chunk']:.2f}, within 10 % after "
          f"{'never' if near is None else f'{near * 1e3:.0f} ms'})")
    print(f"slowdown after a sleep: {result['slowdown_after_sleep']:.2f}x")
    if args.json:
        with open(args.json, "w") as out:
            json.dump(result, out, indent=2)
    return 0


if __name__ == "__main__":
    sys.exit(main())
