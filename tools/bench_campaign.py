#!/usr/bin/env python3
"""Time per case, Ray's overhead per case and the speed-up from 1 to 2 workers of a campaign (``mpca-campaign``).

Takes the first ``--cases`` cases of a campaign file (default the example: 20 s flights, MPCA and MOIC) and, per
round:

1. flies every run serially in this process (``flight.result_row``): the time per run without Ray;
2. starts a local Ray with 1 worker, warms it (one short run per worker: process start and imports are a one-off
   cost, reported apart), then runs the same jobs through the campaign's own path (``execute.run_jobs`` storing
   each row in a DuckDB file): overhead per run = (wall − Σ in-process times) / runs, and, against the tasks' own
   times, (wall − Σ task times) / runs;
3. the same with 2 workers: speed-up = wall(1 worker) / wall(2 workers). The two are timed in the order
   1, 2, 2, 1 workers on the first half of the jobs, then the second (each sum covers every job once): this VM's
   speed drifts by tens of per cent within minutes, and run one after the other, the two walls measured the
   drift as much as the workers (1.64-2.69× in one set of rounds, above the 2× two cores can give);
4. as a control, the same jobs on 2 plain processes (``concurrent.futures``, warm): what this machine gives two
   processes right now, with no Ray at all (on a busy machine the speed-up cannot exceed it).

Ray's start (``ray.init``) is timed apart. Ray runs its workers at nice 15; here they run at this process's own
niceness (``RAY_worker_niceness``), so that on a busy machine the in-process baseline and the workers compete
for the cores alike. Prints one line per round and the range over the rounds; ``--json`` writes them. Run it on
a quiet machine (check ``uptime``): the speed-up can only show the cores that are free.
"""
from __future__ import annotations

import argparse
import json
import multiprocessing
import os
import sys
import tempfile
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import replace
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
os.environ["RAY_worker_niceness"] = str(os.nice(0))   # the workers at this process's priority (docstring)

from mpca.sim_client.campaign.driver import plan_campaign  # noqa: E402  (first: one BLAS thread before numpy)
from mpca.sim_client.campaign.execute import Job, run_jobs, start_ray, stop_ray  # noqa: E402
from mpca.sim_client.campaign.flight import result_row  # noqa: E402
from mpca.sim_client.campaign.spec import load_campaign_file  # noqa: E402
from mpca.sim_client.campaign.store import ResultStore  # noqa: E402

WARM_UP_S = 0.2   # duration of the warm-up flights


def _serial(jobs: list[Job], vehicle, name: str) -> float:
    result_row(replace(jobs[0].case, duration_s=WARM_UP_S), jobs[0].allocator, vehicle, name)   # imports, HiGHS
    start = time.perf_counter()
    for job in jobs:
        result_row(job.case, job.allocator, vehicle, name)
    return time.perf_counter() - start


def _on_ray(jobs: list[Job], vehicle, name: str, workers: int, folder: Path) -> dict:
    t0 = time.perf_counter()
    concurrency = start_ray(None, workers)
    init_s = time.perf_counter() - t0
    try:
        warm = [Job(replace(j.case, duration_s=WARM_UP_S), j.allocator) for j in jobs[:workers]]
        t1 = time.perf_counter()
        run_jobs(warm, vehicle, name, lambda row: None, concurrency)
        warm_s = time.perf_counter() - t1
        tasks: list[float] = []
        with ResultStore(folder / f"bench_{workers}_{time.time_ns()}.duckdb") as store:
            def keep(row: dict) -> None:
                store.add(row)
                tasks.append(row["wall_s"])

            t2 = time.perf_counter()
            assert run_jobs(jobs, vehicle, name, keep, concurrency)
            wall = time.perf_counter() - t2
    finally:
        stop_ray()
    return {"init_s": init_s, "warm_up_s": warm_s, "wall_s": wall, "task_sum_s": sum(tasks)}


def _plain_processes(jobs: list[Job], vehicle, name: str, workers: int) -> float:
    with ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("spawn")) as pool:   # no fork of Ray
        list(pool.map(result_row, [replace(j.case, duration_s=WARM_UP_S) for j in jobs[:workers]],
                      [j.allocator for j in jobs[:workers]], [vehicle] * workers, [name] * workers))
        start = time.perf_counter()
        list(pool.map(result_row, [j.case for j in jobs], [j.allocator for j in jobs], [vehicle] * len(jobs),
                      [name] * len(jobs)))
        return time.perf_counter() - start


def _sum(halves: list[dict]) -> dict:
    return {key: sum(h[key] for h in halves) for key in halves[0]}


def _round(jobs: list[Job], vehicle, name: str, folder: Path) -> dict:
    """One round: in-process, then 1 and 2 workers in the order 1, 2, 2, 1 (the first half of the jobs, then the
    second), so that a drift of the machine's speed during the round weighs on both alike, then 2 plain processes."""
    serial = _serial(jobs, vehicle, name)
    half = len(jobs) // 2
    first, second = jobs[:half], jobs[half:]
    one_a = _on_ray(first, vehicle, name, 1, folder)
    two_a = _on_ray(first, vehicle, name, 2, folder)
    two_b = _on_ray(second, vehicle, name, 2, folder)
    one_b = _on_ray(second, vehicle, name, 1, folder)
    one, two = _sum([one_a, one_b]), _sum([two_a, two_b])
    plain = _plain_processes(jobs, vehicle, name, 2)
    n = len(jobs)
    return {"runs": n, "per_run_s": serial / n, "serial_s": serial, "one_worker": one, "two_workers": two,
            "overhead_per_run_s": (one["wall_s"] - serial) / n,
            "overhead_vs_tasks_per_run_s": (one["wall_s"] - one["task_sum_s"]) / n,
            "overhead_pct": 100.0 * (one["wall_s"] - serial) / serial,
            "speed_up": one["wall_s"] / two["wall_s"],
            "speed_up_halves": [one_a["wall_s"] / two_a["wall_s"], one_b["wall_s"] / two_b["wall_s"]],
            "plain_two_processes_s": plain, "plain_speed_up": serial / plain, "load_1min": os.getloadavg()[0]}


def _line(r: dict) -> str:
    return (f"{r['runs']} runs: {r['per_run_s']:.3f} s per run in-process; 1 worker {r['one_worker']['wall_s']:.2f} s "
            f"(overhead {1e3 * r['overhead_per_run_s']:+.1f} ms per run = {r['overhead_pct']:+.1f} %, "
            f"{1e3 * r['overhead_vs_tasks_per_run_s']:+.1f} ms against the tasks' own times); 2 workers "
            f"{r['two_workers']['wall_s']:.2f} s: speed-up {r['speed_up']:.2f}x (halves "
            f"{r['speed_up_halves'][0]:.2f}, {r['speed_up_halves'][1]:.2f}; 2 plain processes: "
            f"{r['plain_speed_up']:.2f}x); ray.init "
            f"{r['one_worker']['init_s']:.1f} s, warm-up {r['one_worker']['warm_up_s']:.1f} s (two starts); "
            f"load {r['load_1min']:.2f}")


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--campaign", type=Path, default=ROOT / "schemas" / "campaigns" / "example.toml")
    parser.add_argument("--cases", type=int, default=12,
                        help="the first K cases (each with every allocator; default: %(default)s)")
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--json", type=Path)
    args = parser.parse_args(argv)
    plan = plan_campaign(load_campaign_file(args.campaign))
    keep = {c.case_id for c in plan.cases[:args.cases]}
    jobs = [j for j in plan.jobs if j.case.case_id in keep]
    rounds = []
    with tempfile.TemporaryDirectory() as folder:
        for _ in range(args.rounds):
            rounds.append(_round(jobs, plan.vehicle, plan.spec.name, Path(folder)))
            print(_line(rounds[-1]), flush=True)
    for key, label in (("per_run_s", "s per run"), ("overhead_pct", "% overhead"),
                       ("overhead_vs_tasks_per_run_s", "s overhead against the tasks' times"),
                       ("speed_up", "x speed-up"), ("plain_speed_up", "x speed-up of 2 plain processes")):
        values = [r[key] for r in rounds]
        print(f"range: {min(values):.3g} .. {max(values):.3g} {label}")
    if args.json:
        args.json.write_text(json.dumps(rounds, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
