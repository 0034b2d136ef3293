"""What a campaign found, from its database: per-allocator statistics, the worst cases, failures by kind.

The queries read the temporary view ``plan_runs`` (the rows of the campaign as planned now,
:meth:`~.store.ResultStore.set_plan`); the formatting functions are pure. MSE percentiles are over the bounded
runs (status ok, not unstable); an unstable run ranks worse than any bounded one, the earlier the worse.
"""
from __future__ import annotations

import math

from .progress import clock_text
from .store import ResultStore

__all__ = ["allocator_stats", "worst_runs", "failed_runs", "failure_table", "pair_stats", "describe_case", "format_summary"]

WORST_SHOWN = 5

_BOUNDED = "status = 'ok' AND NOT unstable"


def allocator_stats(store: ResultStore, allocators: list[str]) -> list[dict]:
    """Per allocator: runs, failed, unstable, pitch-MSE percentiles (bounded runs), compute p99 median and max."""
    rows = store.query(f"""
        SELECT allocator, count(*) AS runs, count(*) FILTER (WHERE status = 'failed') AS failed,
               count(*) FILTER (WHERE unstable) AS unstable,
               quantile_cont(pitch_mse, 0.5) FILTER (WHERE {_BOUNDED}) AS mse_p50,
               quantile_cont(pitch_mse, 0.9) FILTER (WHERE {_BOUNDED}) AS mse_p90,
               quantile_cont(pitch_mse, 0.99) FILTER (WHERE {_BOUNDED}) AS mse_p99,
               max(pitch_mse) FILTER (WHERE {_BOUNDED}) AS mse_max,
               median(compute_p99_ms) AS compute_p99_median_ms, max(compute_p99_ms) AS compute_p99_max_ms,
               sum(wall_s) AS cpu_s
        FROM plan_runs GROUP BY allocator""")
    order = {a: i for i, a in enumerate(allocators)}
    return sorted(rows, key=lambda r: order.get(r["allocator"], len(order)))


def worst_runs(store: ResultStore, allocator: str, n: int = WORST_SHOWN) -> list[dict]:
    """The n worst runs of an allocator: unstable first (earliest first), then by pitch MSE; failed runs last."""
    return store.query("""
        SELECT * FROM plan_runs WHERE allocator = ?
        ORDER BY status = 'failed', unstable DESC, unstable_time_s ASC NULLS LAST, pitch_mse DESC NULLS LAST
        LIMIT ?""", [allocator, n])


def failed_runs(store: ResultStore, n: int = WORST_SHOWN) -> list[dict]:
    """Up to n runs that raised, in case order."""
    return store.query("SELECT * FROM plan_runs WHERE status = 'failed' ORDER BY case_id, allocator LIMIT ?", [n])


def failure_table(store: ResultStore) -> list[dict]:
    """Per allocator, failed surface and kind: runs, unstable, failed, median pitch MSE of the bounded ones."""
    return store.query(f"""
        SELECT allocator, failure_surface, coalesce(failure_kind, '-') AS failure_kind, count(*) AS runs,
               count(*) FILTER (WHERE unstable) AS unstable, count(*) FILTER (WHERE status = 'failed') AS failed,
               median(pitch_mse) FILTER (WHERE {_BOUNDED}) AS mse_median
        FROM plan_runs GROUP BY ALL ORDER BY failure_surface, failure_kind, allocator""")


def pair_stats(store: ResultStore, reference: str, other: str) -> dict:
    """Case by case, ``other`` against ``reference``: cases flown by both, where the reference is better (lower
    pitch MSE, or bounded where the other is unstable), the median MSE ratio other/reference (both bounded)."""
    return store.query(f"""
        WITH a AS (SELECT * FROM plan_runs WHERE allocator = ? AND status = 'ok'),
             b AS (SELECT * FROM plan_runs WHERE allocator = ? AND status = 'ok')
        SELECT count(*) AS cases,
               count(*) FILTER (WHERE (NOT a.unstable AND b.unstable)
                                   OR (a.unstable = b.unstable AND a.pitch_mse < b.pitch_mse)) AS reference_better,
               count(*) FILTER (WHERE a.unstable AND NOT b.unstable) AS only_reference_unstable,
               count(*) FILTER (WHERE b.unstable AND NOT a.unstable) AS only_other_unstable,
               median(b.pitch_mse / a.pitch_mse) FILTER (WHERE NOT a.unstable AND NOT b.unstable) AS median_ratio
        FROM a JOIN b USING (case_id)""", [reference, other])[0]


def describe_case(row: dict) -> str:
    """A case's parameters in one line: actuators, failure, and what the allocator is told wrong."""
    parts = [f"ζ {row['zeta']:.3g}, ωn {row['omega_n_wing_rad_s']:.3g}/{row['omega_n_tail_rad_s']:.3g}/"
             f"{row['omega_n_body_rad_s']:.3g} rad/s"]
    if row["failure_surface"] == "none":
        parts.append("no failure")
    else:
        kind = row["failure_kind"]
        if kind == "locked":
            where = row["lock_position_deg"]
            what = "locked " + ("in place" if where is None else f"at {where:.3g}°")
        else:
            what = f"loses {row['loss_fraction']:.0%}" if kind == "loss" else "floats"
        parts.append(f"{row['failure_surface']} {what} at {row['failure_time_s']:.3g} s")
    if row["effectiveness_error"]:
        parts.append(f"G ±{row['effectiveness_error']:.0%} (seed {row['seed']})")
    for key, label in (("model_zeta_error", "model ζ"), ("model_omega_n_error", "model ωn")):
        if row[key]:
            parts.append(f"{label} {row[key]:+.0%}")
    if row["delay_steps"]:
        parts.append(f"delay {row['delay_steps']} step{'s' if row['delay_steps'] > 1 else ''}")
    return "; ".join(parts)


def _g(x) -> str:
    return "-" if x is None or (isinstance(x, float) and not math.isfinite(x)) else f"{x:.3g}"


def _outcome(row: dict) -> str:
    if row["status"] == "failed":
        return "FAILED: " + (row["error"] or "").strip().splitlines()[-1][:120]
    if row["unstable"]:
        return f"unstable at {row['unstable_time_s']:g} s"
    return f"pitch MSE {_g(row['pitch_mse'])}, max {_g(row['pitch_max_err'])} rad/s"


def _unstable_by_failure(failures: list[dict]) -> list[str]:
    """One line per failed surface and kind where some allocator went unstable: ``unstable/runs`` per allocator."""
    cells: dict[tuple[str, str], list[str]] = {}
    for r in failures:
        cells.setdefault((r["failure_surface"], r["failure_kind"]), []).append(
            f"{r['allocator']} {r['unstable']}/{r['runs']}")
    unstable = {(r["failure_surface"], r["failure_kind"]) for r in failures if r["unstable"]}
    return [f"  {surface} {kind}: {', '.join(cells[(surface, kind)])}" for surface, kind in cells
            if (surface, kind) in unstable]


def format_summary(stats: list[dict], worst: dict[str, list[dict]], pairs: dict[tuple[str, str], dict],
                   failures: list[dict] = (), failed: list[dict] = ()) -> str:
    """The end-of-campaign summary as text (stats from :func:`allocator_stats`, worst from :func:`worst_runs`,
    failures from :func:`failure_table`, failed from :func:`failed_runs`)."""
    lines = ["pitch MSE (rad/s)² over the bounded runs; compute: each run's p99 step time, median and max over runs; "
             "Σ wall: the runs' own wall time",
             f"{'allocator':10s}{'runs':>6s}{'failed':>7s}{'unstable':>9s}{'MSE p50':>10s}{'p90':>10s}{'p99':>10s}"
             f"{'max':>10s}{'compute p99 ms':>16s}{'max':>8s}{'Σ wall':>10s}"]
    for s in stats:
        mse = "".join(f"{_g(s[k]):>10s}" for k in ("mse_p50", "mse_p90", "mse_p99", "mse_max"))
        lines.append(f"{s['allocator']:10s}{s['runs']:6d}{s['failed']:7d}{s['unstable']:9d}{mse}"
                     f"{_g(s['compute_p99_median_ms']):>16s}{_g(s['compute_p99_max_ms']):>8s}"
                     f"{clock_text(s['cpu_s'] or 0.0):>10s}")
    for (ref, other), p in pairs.items():
        lines.append(f"{ref} vs {other}: {p['cases']} cases flown by both; {ref} better in {p['reference_better']}; "
                     f"unstable only with {other}: {p['only_other_unstable']}, only with {ref}: "
                     f"{p['only_reference_unstable']}; median MSE ratio {other}/{ref} {_g(p['median_ratio'])}")
    by_failure = _unstable_by_failure(list(failures))
    if by_failure:
        lines += ["unstable runs by failure (where any):", *by_failure]
    sections = [(f"worst runs of {a}", [r for r in rows if r["status"] == "ok"]) for a, rows in worst.items()]
    for title, rows in sections + [("runs that raised", list(failed))]:
        if rows:
            lines.append(f"{title}:")
            lines += [f"  {r['case_id']} {r['allocator']}  {_outcome(r)}  |  {describe_case(r)}" for r in rows]
    return "\n".join(lines)
