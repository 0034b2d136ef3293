"""The campaign driver: plan the runs, skip the stored ones, fly the rest on Ray, store each row as it arrives.

This is the imperative shell around the pure parts (:mod:`.spec`, :mod:`.cases`, :mod:`.perturb`): it owns the
database (:mod:`.store`), Ray (:mod:`.execute`) and the progress bar. Output folder layout::

    OUT/campaign.duckdb     the results (table runs, one row per case and allocator; table campaign_starts)
    OUT/runs.parquet        the campaign's rows, exported at the end of every invocation
    OUT/report/             with --report: report.md and its PNG figures
"""
from __future__ import annotations

import sys
from dataclasses import dataclass
from pathlib import Path
from typing import TextIO

from mpca.schemas.vehicle import Vehicle, load_vehicle

from .cases import Case, expand, vehicle_digest
from .execute import Job, run_jobs, start_ray, stop_ray
from .flight import package_version
from .progress import ProgressBar
from .spec import CampaignSpec
from .store import ResultStore

__all__ = ["CampaignError", "Plan", "plan_campaign", "select_jobs", "Outcome", "run_campaign", "DATABASE_NAME",
           "PARQUET_NAME"]

DATABASE_NAME = "campaign.duckdb"
PARQUET_NAME = "runs.parquet"


class CampaignError(RuntimeError):
    """A campaign that cannot start as asked (e.g. its output already holds runs and --resume was not given)."""


@dataclass(frozen=True)
class Plan:
    """A campaign file expanded: the vehicle, the cases, and the jobs (every case with every allocator)."""

    spec: CampaignSpec
    vehicle: Vehicle
    cases: tuple[Case, ...]
    jobs: tuple[Job, ...]


def plan_campaign(spec: CampaignSpec) -> Plan:
    """Load the campaign's vehicle and expand its cases (raises CampaignFileError or VehicleFileError)."""
    vehicle = load_vehicle(spec.vehicle_path)
    cases = tuple(expand(spec, vehicle, vehicle_digest(spec.vehicle_path)))
    return Plan(spec, vehicle, cases, tuple(Job(c, a) for c in cases for a in spec.allocators))


def select_jobs(jobs: tuple[Job, ...], stored: set[tuple[str, str]], limit: int | None) -> list[Job]:
    """The jobs not stored yet, in plan order; with ``limit``, only those of the first ``limit`` cases that have
    any left (a case's allocators run together)."""
    todo = [j for j in jobs if j.key not in stored]
    if limit is None:
        return todo
    keep = set(list(dict.fromkeys(j.case.case_id for j in todo))[:max(limit, 0)])
    return [j for j in todo if j.case.case_id in keep]


@dataclass(frozen=True)
class Outcome:
    """What an invocation did: planned runs, those stored before it, those it ran, and whether it finished."""

    planned: int
    stored_before: int
    ran: int
    stored_after: int
    complete: bool    # False: stopped by Ctrl-C or SIGTERM (what was stored stays)
    database: Path
    parquet: Path


def _to_run(store: ResultStore, plan: Plan, resume: bool, limit: int | None, retry_failed: bool) -> list[Job]:
    keys = {j.key for j in plan.jobs}
    stored = store.stored_keys() & keys
    if stored and not resume and (retry_failed or select_jobs(plan.jobs, stored, limit)):
        raise CampaignError(f"{store.path} already holds {len(stored)} of the {len(keys)} runs of this campaign: "
                            f"give --resume to run the other {len(keys) - len(stored)}, or another --out")
    if retry_failed:
        store.delete_failed(keys)
        stored = store.stored_keys() & keys
    return select_jobs(plan.jobs, stored, limit)


def run_campaign(plan: Plan, out_dir: str | Path, *, address: str | None = None, workers: int | None = None,
                 resume: bool = False, limit: int | None = None, retry_failed: bool = False,
                 stream: TextIO | None = None) -> Outcome:
    """Run what is left of ``plan`` on Ray, storing each row in ``out_dir``/campaign.duckdb as it arrives.

    Ray is started (or joined, with ``address``) only when there is something to run, and always shut down.
    """
    out = Path(out_dir)
    stream = stream or sys.stderr
    with ResultStore(out / DATABASE_NAME) as store:
        store.set_plan([j.key for j in plan.jobs])
        todo = _to_run(store, plan, resume, limit, retry_failed)
        stored_before = len(store.stored_keys() & {j.key for j in plan.jobs})
        store.log_start(plan.spec.name, plan.spec.source, package_version(), len(plan.jobs), len(todo))
        print(f"campaign {plan.spec.name}: {len(plan.cases)} cases × {len(plan.spec.allocators)} allocators = "
              f"{len(plan.jobs)} runs; {stored_before} stored, {len(todo)} to run", file=stream, flush=True)
        complete = True
        if todo:
            bar = ProgressBar(len(todo), stream)

            def on_row(row: dict) -> None:
                store.add(row)
                bar.update(row)

            try:
                complete = run_jobs(todo, plan.vehicle, plan.spec.name, on_row, start_ray(address, workers))
            finally:
                bar.finish()
                stop_ray()
        parquet = store.export_parquet(out / PARQUET_NAME)
        stored_after = len(store.stored_keys() & {j.key for j in plan.jobs})
        return Outcome(len(plan.jobs), stored_before, stored_after - stored_before, stored_after, complete,
                       store.path, parquet)
