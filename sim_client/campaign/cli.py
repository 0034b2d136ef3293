"""``mpca-campaign``: fly a dispersion campaign on Ray, store the results in DuckDB, summarise, plot.

::

    mpca-campaign schemas/campaigns/example.toml                      # local Ray, all cores
    mpca-campaign big.toml --out out/big --workers 2 --resume          # continue where it stopped
    mpca-campaign big.toml --address ray://head:10001                  # on a Ray cluster
    mpca-campaign big.toml --resume --limit 0 --report                 # no new runs: summary and report only

Exit codes: 0 done (failed and unstable runs are results); 2 a campaign or vehicle file that cannot be used, or
an output that already holds runs without --resume (one line on stderr); 130 stopped by Ctrl-C or SIGTERM (what
was stored stays; --resume continues).
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

from mpca.schemas.vehicle import VehicleFileError

from .driver import CampaignError, plan_campaign, run_campaign
from .spec import CampaignFileError, load_campaign_file
from .store import ResultStore
from .summary import allocator_stats, failed_runs, failure_table, format_summary, pair_stats, worst_runs

PROG = "mpca-campaign"
DEFAULT_OUT = Path("out") / "campaigns"


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog=PROG, description=__doc__.split("\n\n")[0].split(": ", 1)[1],
                                formatter_class=argparse.RawDescriptionHelpFormatter,
                                epilog="The campaign file's layout: mpca.sim_client.campaign.spec (README, "
                                       "'Dispersion campaigns').")
    p.add_argument("campaign", type=Path, help="the campaign file (TOML)")
    p.add_argument("--out", type=Path, help=f"output folder (default {DEFAULT_OUT}/<campaign name>)")
    p.add_argument("--address", help="join this Ray cluster (ray://HOST:10001 or HOST:6379) instead of starting "
                                     "a local Ray on 127.0.0.1")
    p.add_argument("--workers", type=int, help="local: Ray's CPUs (default all cores); cluster: tasks in flight "
                                               "(default the cluster's CPUs)")
    p.add_argument("--resume", action="store_true", help="skip the runs already stored in the output")
    p.add_argument("--retry-failed", action="store_true", help="with --resume: run the failed runs again")
    p.add_argument("--limit", type=int, metavar="K", help="run at most K more cases (0: none, summary only)")
    p.add_argument("--report", action="store_true", help="write OUT/report/report.md with its plots")
    return p


def _summary(database: Path, keys: list, allocators: list[str]) -> str:
    with ResultStore(database) as store:
        store.set_plan(keys)
        stats = allocator_stats(store, allocators)
        worst = {a: worst_runs(store, a) for a in allocators}
        pairs = {(allocators[0], other): pair_stats(store, allocators[0], other) for other in allocators[1:]}
        failures, failed = failure_table(store), failed_runs(store)
    return format_summary(stats, worst, pairs, failures, failed)


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    if args.workers is not None and args.workers < 1:
        print(f"{PROG}: --workers {args.workers}: expected at least 1", file=sys.stderr)
        return 2
    try:
        plan = plan_campaign(load_campaign_file(args.campaign))
        out = args.out or DEFAULT_OUT / plan.spec.name
        outcome = run_campaign(plan, out, address=args.address, workers=args.workers, resume=args.resume,
                               limit=args.limit, retry_failed=args.retry_failed)
    except (CampaignFileError, VehicleFileError, CampaignError) as err:
        print(f"{PROG}: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"{PROG}: interrupted; the runs stored so far stay (--resume continues)", file=sys.stderr)
        return 130
    keys = [j.key for j in plan.jobs]
    print(_summary(outcome.database, keys, list(plan.spec.allocators)))
    print(f"{outcome.stored_after}/{outcome.planned} runs stored in {outcome.database} ({outcome.ran} this time); "
          f"Parquet: {outcome.parquet}")
    if args.report:
        from .report import write_report   # matplotlib only when asked for
        print(f"report: {write_report(plan, outcome.database, out / 'report')}")
    if not outcome.complete:
        print(f"{PROG}: stopped; {outcome.planned - outcome.stored_after} runs left (--resume continues)",
              file=sys.stderr)
        return 130
    return 0


if __name__ == "__main__":
    sys.exit(main())
