"""``--report``: what a person looks at after a campaign, as PNG figures and a Markdown page (``report.md``).

- **Robustness maps**, one figure per failure kind and other allocator: for each failed surface, the ratio of the
  other allocator's pitch-rate MSE to the reference's (the campaign's first allocator, MPCA in ours) over the
  kind's own axis (lock position, loss fraction; failure time for floating) and an actuator axis (the ωn of the
  failed surface's group when it is dispersed, else the most dispersed axis). Each cell is the median over its
  cases of log10 ratio; a run that went unstable counts as ±:data:`UNSTABLE_DECADES` decades (red: the other is
  worse), and a cell where the other allocator went unstable in most cases is marked U.
- **Distributions**: the cumulative distribution of pitch MSE (bounded runs) and of compute-time p99 per
  allocator.
- **Sensitivity**: for each dispersed numeric axis, the median pitch MSE per value (or bin), per allocator, and
  the share of unstable runs.
- **Worst cases**: the worst run of each allocator, flown again in-process with every allocator (a case is
  reproducible from its parameters), its pitch and roll rate errors over time.
"""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from .cases import Case
from .driver import Plan
from .flight import fly, package_version
from .store import ResultStore
from .summary import allocator_stats, describe_case, failure_table, pair_stats, worst_runs

__all__ = ["write_report", "map_cells", "UNSTABLE_DECADES"]

UNSTABLE_DECADES = 4.0   # an unstable run against a bounded one: drawn as this many decades of MSE ratio
MAX_CATEGORIES = 10      # an axis with more distinct values than this is binned
BINS = 6                 # bins of a binned axis: a 1000-case campaign puts a few cases in each map cell
TINY_MSE = 1e-300        # a perfect run (MSE 0) still has a ratio
NUMERIC_AXES = ("zeta", "omega_n_wing_rad_s", "omega_n_tail_rad_s", "omega_n_body_rad_s", "failure_time_s",
                "lock_position_deg", "loss_fraction", "effectiveness_error", "model_zeta_error",
                "model_omega_n_error", "delay_steps")
KIND_AXIS = {"locked": "lock_position_deg", "loss": "loss_fraction", "floating": "failure_time_s"}


def _pyplot():
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    return plt


def _levels(values: np.ndarray) -> tuple[np.ndarray, list[str]]:
    """(index of each value's level, level labels): the distinct values, or equal-width bins if too many."""
    distinct = np.unique(values)
    if distinct.size <= MAX_CATEGORIES:
        return np.searchsorted(distinct, values), [f"{v:g}" for v in distinct]
    edges = np.linspace(distinct[0], distinct[-1], BINS + 1)
    index = np.clip(np.searchsorted(edges, values, side="right") - 1, 0, BINS - 1)
    return index, [f"{(a + b) / 2:.3g}" for a, b in zip(edges[:-1], edges[1:])]


def _log_ratio(ref: dict, other: dict) -> float:
    if ref["unstable"] or other["unstable"]:
        return 0.0 if ref["unstable"] and other["unstable"] else (
            UNSTABLE_DECADES if other["unstable"] else -UNSTABLE_DECADES)
    ratio = other["pitch_mse"] / max(ref["pitch_mse"], TINY_MSE)
    return float(np.clip(math.log10(max(ratio, TINY_MSE)), -UNSTABLE_DECADES, UNSTABLE_DECADES))


def _ratio_text(ratio: float) -> str:
    """A cell's ratio, short: 0.4×, 7.5×, 150×, 1e4×."""
    if ratio < 10:
        return f"{ratio:.1f}×"
    if ratio < 1000:
        return f"{ratio:.0f}×"
    return f"{ratio:.0e}".replace("e+0", "e").replace("e+", "e") + "×"


def map_cells(x: np.ndarray, y: np.ndarray, value: np.ndarray, other_unstable: np.ndarray):
    """The map's cells: (median value per cell (ny, nx), NaN where empty; majority-unstable mask; x labels;
    y labels)."""
    xi, xl = _levels(x)
    yi, yl = _levels(y)
    cells = np.full((len(yl), len(xl)), np.nan)
    unstable = np.zeros_like(cells, dtype=bool)
    for j in range(len(yl)):
        for i in range(len(xl)):
            inside = (xi == i) & (yi == j)
            if inside.any():
                cells[j, i] = np.median(value[inside])
                unstable[j, i] = other_unstable[inside].mean() > 0.5
    return cells, unstable, xl, yl


def _y_axis(rows: list[dict], own: str, x_axis: str) -> str | None:
    """The map's second axis: ``own`` (the failed surface's ωn) if dispersed, else the most dispersed one."""
    spread = {a: len({r[a] for r in rows if r[a] is not None}) for a in NUMERIC_AXES if a != x_axis}
    if spread.get(own, 0) > 1:
        return own
    best = max(spread, key=spread.get)
    return best if spread[best] > 1 else None


def _pairs(rows: list[dict], reference: str, other: str) -> list[tuple[dict, dict]]:
    by_key = {(r["case_id"], r["allocator"]): r for r in rows if r["status"] == "ok"}
    return [(r, by_key[(r["case_id"], other)]) for (cid, a), r in by_key.items()
            if a == reference and (cid, other) in by_key]


def _draw_map(ax, pairs: list[tuple[dict, dict]], surface: str, group: str, x_axis: str, other: str,
              reference: str):
    y_axis = _y_axis([p[0] for p in pairs], f"omega_n_{group}_rad_s", x_axis)
    x = np.array([p[0][x_axis] if p[0][x_axis] is not None else math.nan for p in pairs], dtype=float)
    keep = np.isfinite(x)
    y = np.array([p[0][y_axis] for p in pairs], dtype=float) if y_axis else np.zeros(len(pairs))
    value = np.array([_log_ratio(a, b) for a, b in pairs])
    unstable = np.array([bool(b["unstable"]) for _, b in pairs])
    cells, mask, xl, yl = map_cells(x[keep], y[keep], value[keep], unstable[keep])
    image = ax.imshow(cells, origin="lower", cmap="RdBu_r", vmin=-UNSTABLE_DECADES, vmax=UNSTABLE_DECADES,
                      aspect="auto")
    for (j, i), v in np.ndenumerate(cells):
        if np.isfinite(v):
            ax.text(i, j, "U" if mask[j, i] else _ratio_text(10 ** v), ha="center", va="center", fontsize=7,
                    color="white" if abs(v) > 0.6 * UNSTABLE_DECADES else "black")
    ax.set_xticks(range(len(xl)), xl, fontsize=7, rotation=45)
    ax.set_yticks(range(len(yl)), yl if y_axis else [""], fontsize=7)
    ax.set_xlabel(x_axis, fontsize=8)
    ax.set_ylabel(y_axis or "", fontsize=8)
    ax.set_title(f"{surface}: {other}/{reference} MSE", fontsize=9)
    return image


def _robustness_maps(rows: list[dict], allocators: list[str], groups: dict[str, str],
                     out: Path) -> list[tuple[str, Path]]:
    plt, made = _pyplot(), []
    reference = allocators[0]
    for other in allocators[1:]:
        pairs = _pairs(rows, reference, other)
        for kind, x_axis in KIND_AXIS.items():
            surfaces = sorted({a["failure_surface"] for a, _ in pairs if a["failure_kind"] == kind
                               and a[x_axis] is not None})
            if not surfaces:
                continue
            cols = min(3, len(surfaces))
            fig, axes = plt.subplots(math.ceil(len(surfaces) / cols), cols, squeeze=False, layout="constrained",
                                     figsize=(4.4 * cols + 1, 3.6 * math.ceil(len(surfaces) / cols) + 0.4))
            for ax, surface in zip(axes.flat, surfaces):
                chosen = [p for p in pairs if p[0]["failure_surface"] == surface and p[0]["failure_kind"] == kind]
                image = _draw_map(ax, chosen, surface, groups[surface], x_axis, other, reference)
            for ax in list(axes.flat)[len(surfaces):]:
                ax.set_visible(False)
            fig.colorbar(image, ax=axes, label=f"log10 MSE ratio ({other} worse: red)")
            fig.suptitle(f"{kind}: pitch-rate MSE of {other} over {reference}")
            path = out / f"robustness_{kind}_{other}.png"
            fig.savefig(path, dpi=110)
            plt.close(fig)
            made.append((f"{kind} surfaces, {other} against {reference}", path))
    return made


def _distributions(rows: list[dict], allocators: list[str], path: Path) -> Path:
    plt = _pyplot()
    fig, (left, right) = plt.subplots(1, 2, figsize=(11, 4))
    for allocator in allocators:
        mine = [r for r in rows if r["allocator"] == allocator and r["status"] == "ok"]
        bounded = np.sort([r["pitch_mse"] for r in mine if not r["unstable"]])
        unstable = sum(bool(r["unstable"]) for r in mine)
        if bounded.size:
            left.step(bounded, np.arange(1, bounded.size + 1) / len(mine), where="post",
                      label=f"{allocator} ({unstable} of {len(mine)} unstable)")
        compute = np.sort([r["compute_p99_ms"] for r in mine if r["compute_p99_ms"] is not None])
        if compute.size:
            right.step(compute, np.arange(1, compute.size + 1) / compute.size, where="post", label=allocator)
    left.set(xscale="log", xlabel="pitch-rate MSE (rad/s)²", ylabel="share of runs (bounded ones)",
             title="Tracking")
    right.set(xscale="log", xlabel="compute time p99 of a run (ms)", ylabel="share of runs", title="Compute")
    for ax in (left, right):
        ax.grid(True, which="both", alpha=0.3)
        if ax.get_legend_handles_labels()[0]:
            ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def _sensitivity(rows: list[dict], allocators: list[str], path: Path) -> Path | None:
    ok = [r for r in rows if r["status"] == "ok"]
    axes_used = [a for a in NUMERIC_AXES if len({r[a] for r in ok if r[a] is not None}) > 1]
    if not axes_used:
        return None
    plt = _pyplot()
    cols = min(3, len(axes_used))
    fig, axes = plt.subplots(math.ceil(len(axes_used) / cols), cols, squeeze=False,
                             figsize=(4.6 * cols, 3.2 * math.ceil(len(axes_used) / cols)))
    for ax, axis in zip(axes.flat, axes_used):
        have = [r for r in ok if r[axis] is not None]
        index, labels = _levels(np.array([r[axis] for r in have], dtype=float))
        share = ax.twinx()
        for allocator in allocators:
            medians, unstable = [], []
            for level in range(len(labels)):
                cell = [r for r, i in zip(have, index) if i == level and r["allocator"] == allocator]
                bounded = [r["pitch_mse"] for r in cell if not r["unstable"]]
                medians.append(np.median(bounded) if bounded else np.nan)
                unstable.append(100.0 * sum(bool(r["unstable"]) for r in cell) / len(cell) if cell else np.nan)
            line, = ax.plot(range(len(labels)), medians, "o-", label=allocator)
            share.plot(range(len(labels)), unstable, ":", color=line.get_color())
        ax.set(yscale="log", xlabel=axis, ylabel="median pitch MSE")
        ax.set_xticks(range(len(labels)), labels, fontsize=7, rotation=45)
        share.set(ylim=(0, 100), ylabel="unstable % (dotted)")
        ax.legend(fontsize=7)
    for ax in list(axes.flat)[len(axes_used):]:
        ax.set_visible(False)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def _worst_case_figure(case: Case, row: dict, plan: Plan, path: Path) -> Path:
    plt = _pyplot()
    fig, axes = plt.subplots(2, 1, sharex=True, figsize=(10, 5))
    for allocator in plan.spec.allocators:
        series = fly(case, allocator, plan.vehicle).series()
        for ax, axis in zip(axes, (1, 0)):
            ax.plot(series["t"], np.degrees(series["error"][:, axis]), label=allocator, lw=1)
    for ax, name in zip(axes, ("pitch", "roll")):
        ax.set_ylabel(f"{name} rate error (deg/s)")
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=8)
    axes[-1].set_xlabel("t (s)")
    fig.suptitle(f"worst {row['allocator']} run {case.case_id}: {describe_case(row)}", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def _table(header: list[str], rows: list[list]) -> list[str]:
    out = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    return out + ["| " + " | ".join(str(c) for c in row) + " |" for row in rows]


def _g(x) -> str:
    return "-" if x is None else f"{x:.3g}"


def _failure_cell(r: dict | None) -> str:
    if r is None:
        return "-"
    failed = f" ({r['failed']} failed)" if r["failed"] else ""
    return f"{r['unstable']}{failed} of {r['runs']}, {_g(r['mse_median'])}"


def _failure_rows(table: list[dict], allocators: list[str]) -> list[str]:
    """The failure table pivoted: one row per failed surface and kind, a column per allocator."""
    cells: dict[tuple[str, str], dict[str, dict]] = {}
    for r in table:
        cells.setdefault((r["failure_surface"], r["failure_kind"]), {})[r["allocator"]] = r
    rows = [[surface, kind, *(_failure_cell(by.get(a)) for a in allocators)] for (surface, kind), by in cells.items()]
    return _table(["surface", "kind", *allocators], rows)


def _markdown(plan: Plan, store: ResultStore, figures: list[tuple[str, Path]], worst: dict) -> str:
    spec, allocators = plan.spec, list(plan.spec.allocators)
    stats = allocator_stats(store, allocators)
    versions = sorted({r[0] for r in store.query_tuples("SELECT DISTINCT package_version FROM plan_runs")})
    lines = [f"# Campaign `{spec.name}`", "", spec.description, "",
             f"Vehicle `{plan.vehicle.name}`, {spec.duration_s:g} s flights, {len(plan.cases)} cases × "
             f"{len(allocators)} allocators; {sum(s['runs'] for s in stats)} of {len(plan.jobs)} runs stored "
             f"(package {', '.join(versions) or '-'}; this report by {package_version()}). MSE in (rad/s)², "
             "percentiles over the bounded runs.", ""]
    lines += _table(["allocator", "runs", "failed", "unstable", "MSE p50", "p90", "p99", "max",
                     "compute p99 median ms", "max ms"],
                    [[s["allocator"], s["runs"], s["failed"], s["unstable"], _g(s["mse_p50"]), _g(s["mse_p90"]),
                      _g(s["mse_p99"]), _g(s["mse_max"]), _g(s["compute_p99_median_ms"]),
                      _g(s["compute_p99_max_ms"])] for s in stats])
    for other in allocators[1:]:
        p = pair_stats(store, allocators[0], other)
        lines += ["", f"{allocators[0]} against {other}, case by case: {allocators[0]} better in "
                      f"{p['reference_better']} of {p['cases']}; unstable only with {other}: "
                      f"{p['only_other_unstable']}, only with {allocators[0]}: {p['only_reference_unstable']}; "
                      f"median MSE ratio {_g(p['median_ratio'])}."]
    lines += ["", "## Failures by surface and kind", "", "Per allocator: runs unstable (failed) of all, and "
              "the median pitch MSE of the bounded ones.", ""]
    lines += _failure_rows(failure_table(store), allocators)
    lines += ["", "## Figures", ""] + [f"### {title}\n\n![{title}]({path.name})\n" for title, path in figures]
    lines += ["## Worst runs", ""]
    lines += _table(["allocator", "case", "outcome", "parameters"],
                    [[a, f"`{r['case_id']}`", "failed" if r["status"] == "failed" else
                      (f"unstable at {r['unstable_time_s']:g} s" if r["unstable"] else f"MSE {_g(r['pitch_mse'])}"),
                      describe_case(r)] for a, rows in worst.items() for r in rows])
    lines += ["", "A case flies again from its parameters alone:", "", "```python",
              "import json; from mpca.schemas.vehicle import load_vehicle",
              "from mpca.sim_client.campaign.cases import Case; from mpca.sim_client.campaign.flight import fly",
              "case = Case(**json.loads(params_json))     # the row's params_json",
              "report = fly(case, \"mpca\", load_vehicle())   # the campaign's vehicle file", "```", ""]
    return "\n".join(lines)


def write_report(plan: Plan, database: str | Path, out_dir: str | Path) -> Path:
    """Write ``out_dir``/report.md and its figures from the campaign's database; return the Markdown's path."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    allocators = list(plan.spec.allocators)
    with ResultStore(database) as store:
        store.set_plan([j.key for j in plan.jobs])
        rows = store.query("SELECT * FROM plan_runs")
        worst = {a: worst_runs(store, a, 5) for a in allocators}
        figures = _robustness_maps(rows, allocators, {s.name: s.group for s in plan.vehicle.surfaces}, out)
        figures.append(("Distributions of tracking and compute time", _distributions(rows, allocators,
                                                                                    out / "distributions.png")))
        sensitivity = _sensitivity(rows, allocators, out / "sensitivity.png")
        if sensitivity:
            figures.append(("Sensitivity to each dispersed axis", sensitivity))
        cases = {c.case_id: c for c in plan.cases}
        for allocator, runs in worst.items():
            bad = next((r for r in runs if r["status"] == "ok"), None)
            if bad is not None and bad["case_id"] in cases:
                path = _worst_case_figure(cases[bad["case_id"]], bad, plan, out / f"worst_{allocator}.png")
                figures.append((f"Worst {allocator} run, flown again with every allocator", path))
        (out / "report.md").write_text(_markdown(plan, store, figures, worst))
    return out / "report.md"
