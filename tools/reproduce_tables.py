#!/usr/bin/env python3
"""Reproduce the paper's Tables 1 and 2 (Luo et al., AIAA JGCD 2007): every case with MOIC and MPCA, in-process,
and beside them the static peers (weighted pseudo-inverse with redistribution, active-set WLS).

::

    python tools/reproduce_tables.py --json tables.json --md tables.md --plots plots/
    python tools/reproduce_tables.py --cases T1-3,T2-6 --duration 10 --jobs 2
    python tools/reproduce_tables.py --cases T1-1,T2-6 --allocators mpca,moic,wls

Each (case, allocator) run is one task of a ``ProcessPoolExecutor`` (``--jobs``, default 2: the dev machine has
two cores). Runs are deterministic; only the timing fields change between runs.

Outputs:

* ``--json``: ``{"config": {...}, "wall_s": ..., "cases": [{"id": "T1-1", "description": ..., "tail_failure": bool,
  "moic": {...}, "mpca": {...}, "pinv": {...}, "wls": {...}, "paper": {...}, "ratios": {...}, "targets": {...}},
  ...], "targets": {...}}`` (``pinv``/``wls`` when run: ``--allocators``, default all four).
  ``moic``/``mpca``/``pinv``/``wls`` are the metrics objects of ``mpca.sim_client.report`` (``mse``, ``max_err``, ``roll_max``,
  ``yaw_max``, ``unstable`` — rates in rad/s, MSE in (rad/s)² — plus ``wall_s``, ``steps``, compute times and the
  solver/saturation diagnostics); a run that raised has ``{"error": "..."}`` instead.
* ``--md``: Markdown, one table per paper table: our pitch-rate MSE and max error for both allocators, the paper's,
  and the MOIC/MPCA ratios (ours and the paper's) side by side; a table of the other numbers (roll/yaw, compute
  time, wall time, solver statuses, saturation); the static peers' columns next to MPCA's and MOIC's (pitch-rate
  MSE and max error, roll/yaw max error, compute time); one target line per case and the docs/design.md §9 verdicts
  (MPCA against MOIC, the paper's comparison). The same Markdown is printed on stdout at the end.
* ``--plots DIR``: per case ``<id>_rates.png`` (pitch and roll rate error vs time, deg/s; MPCA thick, MOIC thin, as
  the paper's Figs. 5, 6, 8, 10, 12) and ``<id>_surfaces.png`` (the six deflections, deg; cf. Figs. 7, 9, 11, 13, 14).

Targets (docs/design.md §9), checked per case and reported, never hidden:

* MPCA below MOIC on pitch-rate MSE and on max error, and MPCA bounded. A MOIC run that went unstable counts as
  worse than a bounded MPCA run (its metrics cover only the steps before it stopped, so the numbers alone would not
  say so).
* Tail-failure cases (a failed surface of group "tail"): MOIC's pitch-rate MSE ≥ 10× MPCA's, or MOIC unstable.

The paper's absolute numbers come from another vehicle and their units are not stated: compare the ratios.
Exit status: 0 once the outputs are written, whether or not the targets hold (failing lines are printed as such);
1 if a run raised; 2 for bad arguments.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from pathlib import Path

from mpca.schemas.contract import SAMPLE_PERIOD_S

from mpca.schemas.vehicle import VehicleFileError, load_vehicle
from mpca.service.allocator import METHOD_LABELS
from mpca.sim_client.report import finite_or_none, run_case
from mpca.sim_client.scenarios import PAPER_RESULTS, SCENARIO_IDS, SCENARIOS

PROG = "reproduce_tables"
METHODS = METHOD_LABELS  # MPCA first: the longer runs start first, which balances the pool
PEERS = ("pinv", "wls")                    # static peers of MOIC: extra columns, no targets
TAIL_RATIO_TARGET = 10.0


# ---- running --------------------------------------------------------------------------------------------------------
def run_task(case_id: str, method: str, duration_s: float | None, vehicle_path: str | None,
             predict_flow_angles: bool, want_series: bool) -> dict:
    """One (case, allocator) run in a worker process: picklable dict with the metrics (and arrays for plots)."""
    try:
        base = load_vehicle() if vehicle_path is None else load_vehicle(vehicle_path)
        rep = run_case(SCENARIOS[case_id], method, duration_s, base, predict_flow_angles)
        return {"id": case_id, "method": method, "metrics": rep.to_json(),
                "series": rep.series() if want_series else None}
    except Exception as err:  # reported per run; the other runs go on
        return {"id": case_id, "method": method, "metrics": {"error": f"{type(err).__name__}: {err}"},
                "series": None}


def run_all(cases: list[str], pool: ProcessPoolExecutor | None, duration_s, vehicle_path, predict_flow_angles: bool,
            want_series: bool, log=sys.stderr, methods=METHODS) -> dict:
    """{(id, method): task result}, run on ``pool`` (None: in this process); progress lines on ``log``."""
    tasks = [(c, m) for m in methods for c in cases]
    out: dict = {}

    def note(res: dict) -> None:
        met = res["metrics"]
        out[(res["id"], res["method"])] = res
        if "error" in met:
            text = f"ERROR {met['error']}"
        else:
            text = (f"{met['wall_s']:6.2f} s wall, {met['steps']} steps, pitch MSE {met['mse']:.3g}"
                    + (f", UNSTABLE at {met['unstable_time_s']:.2f} s" if met["unstable"] else ""))
        print(f"[{len(out):2d}/{len(tasks)}] {res['id']:5s} {res['method']:4s} {text}", file=log, flush=True)

    if pool is None:
        for c, m in tasks:
            note(run_task(c, m, duration_s, vehicle_path, predict_flow_angles, want_series))
        return out
    futures = [pool.submit(run_task, c, m, duration_s, vehicle_path, predict_flow_angles, want_series)
               for c, m in tasks]
    for fut in as_completed(futures):
        note(fut.result())
    return out


# ---- judging --------------------------------------------------------------------------------------------------------
def _ratio(moic: float | None, mpca: float | None) -> float | None:
    if moic is None or mpca is None:
        return None
    if mpca == 0:
        return math.inf if moic > 0 else None
    return moic / mpca


def is_tail_failure(case_id: str, vehicle) -> bool:
    return any(vehicle.surfaces[f.surface].group == "tail" for _, f in SCENARIOS[case_id].failures)


def judge(mpca: dict, moic: dict, tail: bool) -> dict:
    """The docs/design.md §9 checks for one case; each entry True/False (None: a run is missing)."""
    if "error" in mpca or "error" in moic:
        return {"mse_lower": None, "max_err_lower": None, "mpca_bounded": None,
                "tail_ratio": None if tail else "n/a"}
    bounded = not mpca["unstable"]

    def lower(key: str) -> bool:
        if not bounded:
            return False
        return bool(moic["unstable"] or mpca[key] < moic[key])

    t = {"mse_lower": lower("mse"), "max_err_lower": lower("max_err"), "mpca_bounded": bounded}
    if tail:
        ratio = _ratio(moic["mse"], mpca["mse"])
        t["tail_ratio"] = bool(moic["unstable"] or (ratio is not None and ratio >= TAIL_RATIO_TARGET))
    else:
        t["tail_ratio"] = "n/a"
    return t


def build_cases(cases: list[str], results: dict, vehicle, methods=METHODS) -> list[dict]:
    rows = []
    for cid in cases:
        mpca, moic = results[(cid, "mpca")]["metrics"], results[(cid, "moic")]["metrics"]
        tail = is_tail_failure(cid, vehicle)
        paper = PAPER_RESULTS.get(cid)
        ok = "error" not in mpca and "error" not in moic
        row = {"id": cid, "description": SCENARIOS[cid].description, "tail_failure": tail, "moic": moic,
               "mpca": mpca,
               "ratios": {"mse": finite_or_none(_ratio(moic["mse"], mpca["mse"])) if ok else None,
                          "max_err": finite_or_none(_ratio(moic["max_err"], mpca["max_err"])) if ok else None},
               "targets": judge(mpca, moic, tail)}
        for peer in PEERS:
            if peer in methods:
                row[peer] = results[(cid, peer)]["metrics"]
        if paper is not None:
            row["paper"] = {"mpca_mse": paper.mpca_mse, "moic_mse": paper.moic_mse,
                            "mpca_max_err": paper.mpca_max_error, "moic_max_err": paper.moic_max_error,
                            "moic_unstable": paper.moic_unstable,
                            "ratio_mse": _ratio(paper.moic_mse, paper.mpca_mse),
                            "ratio_max_err": _ratio(paper.moic_max_error, paper.mpca_max_error)}
        rows.append(row)
    return rows


def verdicts(rows: list[dict]) -> dict:
    """The two §9 tracking targets over all the cases run: holds + the failing case ids."""
    fail_a = [r["id"] for r in rows
              if not all(r["targets"][k] is True for k in ("mse_lower", "max_err_lower", "mpca_bounded"))]
    tail_rows = [r for r in rows if r["tail_failure"]]
    fail_b = [r["id"] for r in tail_rows if r["targets"]["tail_ratio"] is not True]
    return {"mpca_below_moic_and_bounded": {"holds": not fail_a, "failing": fail_a, "cases": len(rows)},
            "tail_moic_10x_or_unstable": {"holds": not fail_b, "failing": fail_b, "cases": len(tail_rows)}}


# ---- Markdown -------------------------------------------------------------------------------------------------------
def _g(x) -> str:
    return "—" if x is None else f"{x:.3g}"


def _x(r) -> str:
    if r is None:
        return "—"
    return "∞" if math.isinf(r) else f"{r:.3g}×"


def _ours(met: dict, key: str) -> str:
    if "error" in met:
        return "error"
    v = _g(met[key])
    return f"unstable@{met['unstable_time_s']:.1f}s ({v})" if met["unstable"] else v


def _our_ratio(row: dict, key: str) -> str:
    mpca, moic = row["mpca"], row["moic"]
    if "error" in mpca or "error" in moic:
        return "—"
    if mpca["unstable"]:
        return "MPCA unstable"
    if moic["unstable"]:
        return "MOIC unstable"
    return _x(row["ratios"][key])


def _paper(row: dict, key: str, method: str) -> str:
    p = row.get("paper")
    if p is None:
        return "—"
    if method == "moic" and p["moic_unstable"]:
        return "unstable"
    return _g(p[f"{method}_{key}"])


def _paper_ratio(row: dict, key: str) -> str:
    p = row.get("paper")
    if p is None:
        return "—"
    return "MOIC unstable" if p["moic_unstable"] else _x(p[f"ratio_{key}"])


def _pf(v) -> str:
    return {True: "PASS", False: "**FAIL**", None: "**NO RESULT**"}.get(v, str(v))


def _short(sc) -> str:
    s = f"{sc.zeta:g}; {sc.omega_n_wing:g}, {sc.omega_n_tail:g}, {sc.omega_n_body:g}"
    return s


def _failure_text(cid: str, vehicle) -> str:
    parts = []
    for t_f, f in SCENARIOS[cid].failures:
        name = vehicle.surfaces[f.surface].name.replace("_", " ")
        parts.append(f"{name} locked {math.degrees(f.position_rad):g}°" if f.kind.name == "LOCKED"
                     else f"{name} {f.kind.name.lower()}")
    return ", ".join(parts) or "none"


def _diag(met: dict) -> str:
    if "error" in met:
        return "error"
    counts = met["solver"]["status_counts"]
    other = {k: v for k, v in counts.items() if k != "SOLVED"}
    s = "all solved" if not other else ", ".join(f"{v} {k.lower()}" for k, v in sorted(other.items()))
    if met["solver"]["held_steps"]:
        s += f" ({met['solver']['held_steps']} held)"
    return s + f"; it. max {met['solver']['iterations_max']}"


def _sat(met: dict) -> str:
    if "error" in met or not met["steps"]:
        return "—"
    n = met["steps"]
    pos, rate = met["saturation"]["position_steps"], met["saturation"]["rate_steps"]
    worst_p = max(pos, key=pos.get)
    worst_r = max(rate, key=rate.get)
    bits = []
    if pos[worst_p]:
        bits.append(f"pos {100 * pos[worst_p] / n:.0f}% ({worst_p})")
    if rate[worst_r]:
        bits.append(f"rate {100 * rate[worst_r] / n:.0f}% ({worst_r})")
    return ", ".join(bits) or "none"


def _source_text(src: dict | None) -> str:
    if not src or not src.get("commit"):
        return "unknown"
    text = f"commit {src['commit'][:10]}"
    return text + (f" + uncommitted changes (diff sha256 {src['diff_sha256']})" if src.get("dirty") else "")


def markdown(rows: list[dict], config: dict, verdict: dict, vehicle) -> str:
    L = ["# Paper Tables 1 and 2, reproduced (MOIC vs MPCA" + (", with the static peers)" if any(
            p in r for r in rows for p in PEERS) else ")"), "",
         f"Vehicle `{config['vehicle']}`; {config['duration']}; predictor flow angles "
         f"{'propagated' if config['predict_flow_angles'] else 'held (paper)'}; {config['jobs']} parallel jobs; "
         f"whole run {config['wall_s']:.1f} s wall. Code: {_source_text(config.get('source'))}.", "",
         "Ours: pitch-rate error ω_m − ω, MSE in (rad/s)², max error in rad/s. "
         "Paper: as printed (another vehicle, units not stated; its √MSE exceeds its max error), "
         "so compare the **MOIC/MPCA ratios**, not the values. "
         "`unstable@t` = a body rate left ±3 rad/s at t (the value in brackets covers the steps before).", ""]
    tables = (("Table 1 (nominal)", [r for r in rows if r["id"].startswith("T1")]),
              ("Table 2 (failures)", [r for r in rows if r["id"].startswith("T2")]))
    for title, trs in tables:
        if not trs:
            continue
        L += [f"## {title}", "",
              "| case | ζ; ωn W, T, B | failure | MSE MPCA | MSE MOIC | ratio | paper MSE MPCA | paper MSE MOIC "
              "| paper ratio | max MPCA | max MOIC | ratio | paper max MPCA | paper max MOIC | paper ratio |",
              "|---|---|---|" + "---:|" * 12]
        for r in trs:
            sc = SCENARIOS[r["id"]]
            L.append(f"| {r['id']} | {_short(sc)} | {_failure_text(r['id'], vehicle)} "
                     f"| {_ours(r['mpca'], 'mse')} | {_ours(r['moic'], 'mse')} | {_our_ratio(r, 'mse')} "
                     f"| {_paper(r, 'mse', 'mpca')} | {_paper(r, 'mse', 'moic')} | {_paper_ratio(r, 'mse')} "
                     f"| {_ours(r['mpca'], 'max_err')} | {_ours(r['moic'], 'max_err')} | {_our_ratio(r, 'max_err')} "
                     f"| {_paper(r, 'max_err', 'mpca')} | {_paper(r, 'max_err', 'moic')} "
                     f"| {_paper_ratio(r, 'max_err')} |")
        L.append("")
    L += ["## Other numbers", "",
          "Roll/yaw max error in rad/s; compute = allocator step time p50/p99 in ms; wall = the whole run in s "
          "(with the other jobs running alongside); solver = MPCA steps not SOLVED (held = no usable solution, last "
          "command held), max iterations of a step; saturation = the most-saturated surface's share of steps.", "",
          "| case | roll max MPCA | roll max MOIC | yaw max MPCA | yaw max MOIC | compute MPCA | compute MOIC "
          "| wall MPCA | wall MOIC | steps MPCA/MOIC | MPCA solver | sat. MPCA | sat. MOIC |",
          "|---|" + "---:|" * 9 + "---|---|---|"]
    for r in rows:
        a, b = r["mpca"], r["moic"]

        def c(met, key):
            return "error" if "error" in met else _g(met[key])

        def ct(met):
            return "error" if "error" in met else f"{met['compute_p50_ms']:.2f}/{met['compute_p99_ms']:.2f}"

        def w(met):
            return "error" if "error" in met else f"{met['wall_s']:.2f}"

        steps = "—" if "error" in a or "error" in b else f"{a['steps']}/{b['steps']}"
        L.append(f"| {r['id']} | {c(a, 'roll_max')} | {c(b, 'roll_max')} | {c(a, 'yaw_max')} | {c(b, 'yaw_max')} "
                 f"| {ct(a)} | {ct(b)} | {w(a)} | {w(b)} | {steps} | {_diag(a)} | {_sat(a)} | {_sat(b)} |")
    peers = [p for p in PEERS if any(p in r for r in rows)]
    if peers:
        names = ["mpca", "moic"] + peers
        heads = [n.upper() for n in names]
        L += ["", "## Static peers beside MOIC and MPCA", "",
              "The same runs' pitch-rate MSE ((rad/s)²) and max error (rad/s), roll and yaw max error (rad/s) and "
              "compute time p50/p99 (ms) for every allocator run: PINV = weighted pseudo-inverse with "
              "redistribution (PX4-style), WLS = weighted least squares by the active-set method (Härkegård). "
              "Static, like MOIC: they ignore the actuator dynamics.", "",
              "| case | " + " | ".join(f"MSE {h}" for h in heads) + " | " + " | ".join(f"max {h}" for h in heads)
              + " | " + " | ".join(f"roll max {h}" for h in heads) + " | " + " | ".join(f"yaw max {h}" for h in heads)
              + " | " + " | ".join(f"compute {h}" for h in heads) + " |",
              "|---|" + "---:|" * (5 * len(names))]
        for r in rows:
            mets = [r.get(n, {"error": "not run"}) for n in names]

            def num(met, key):
                return "error" if "error" in met else _g(met[key])

            def comp(met):
                return "error" if "error" in met else f"{met['compute_p50_ms']:.2f}/{met['compute_p99_ms']:.2f}"

            L.append(f"| {r['id']} | " + " | ".join(_ours(m, "mse") for m in mets) + " | "
                     + " | ".join(_ours(m, "max_err") for m in mets) + " | "
                     + " | ".join(num(m, "roll_max") for m in mets) + " | "
                     + " | ".join(num(m, "yaw_max") for m in mets) + " | "
                     + " | ".join(comp(m) for m in mets) + " |")
    L += ["", "## Targets per case (docs/design.md §9)", ""]
    for r in rows:
        t = r["targets"]
        line = (f"- {r['id']}: MPCA < MOIC on pitch MSE {_pf(t['mse_lower'])} ({_our_ratio(r, 'mse')}); "
                f"on max error {_pf(t['max_err_lower'])} ({_our_ratio(r, 'max_err')}); "
                f"MPCA bounded {_pf(t['mpca_bounded'])}")
        if r["tail_failure"]:
            line += (f"; tail failure: MOIC ≥ {TAIL_RATIO_TARGET:g}× MPCA's MSE or unstable "
                     f"{_pf(t['tail_ratio'])} ({_our_ratio(r, 'mse')})")
        for k, met in (("MPCA", r["mpca"]), ("MOIC", r["moic"])):
            if "error" in met:
                line += f"; {k} run raised: {met['error']}"
        L.append(line)
    a, b = verdict["mpca_below_moic_and_bounded"], verdict["tail_moic_10x_or_unstable"]
    L += ["", "## Verdict", "",
          f"- MPCA below MOIC on pitch-rate MSE and max error in every case; MPCA bounded in all "
          f"({a['cases']} cases): " + ("**HOLDS**" if a["holds"] else f"**FAILS** in {', '.join(a['failing'])}"),
          f"- tail-failure cases: MOIC ≥ {TAIL_RATIO_TARGET:g}× MPCA's pitch-rate MSE, or unstable "
          f"({b['cases']} cases): " + ("**HOLDS**" if b["holds"] else f"**FAILS** in {', '.join(b['failing'])}")
          + (" (no tail-failure case run)" if not b["cases"] else ""), ""]
    return "\n".join(L)


# ---- plots ----------------------------------------------------------------------------------------------------------
def plot_case(cid: str, mpca: dict | None, moic: dict | None, directory: Path, mpca_met: dict, moic_met: dict
              ) -> list[Path]:
    """The case's two figures; returns the files written. ``mpca``/``moic``: ``CaseReport.series()`` dicts."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    runs = [(name, s, met, lw) for name, s, met, lw in (("MPCA", mpca, mpca_met, 2.2), ("MOIC", moic, moic_met, 0.8))
            if s is not None]
    if not runs:
        return []
    title = f"{cid}: {SCENARIOS[cid].description}"
    written = []

    fig, axes = plt.subplots(2, 1, figsize=(9, 6), sharex=True)
    for ax, axis, label in ((axes[0], 1, "pitch"), (axes[1], 0, "roll")):
        for name, s, met, lw in runs:
            ax.plot(s["t"], np.degrees(s["error"][:, axis]), lw=lw, color="k" if name == "MPCA" else "tab:red",
                    label=name + (f" (unstable at {met['unstable_time_s']:.1f} s)" if met.get("unstable") else ""))
            if met.get("unstable"):
                ax.axvline(met["unstable_time_s"], color="tab:red", ls=":", lw=1)
        ax.set_ylabel(f"{label} rate error [deg/s]")
        ax.grid(True, alpha=0.3)
    axes[0].legend(loc="upper right", fontsize=8)
    axes[-1].set_xlabel("t [s]")
    fig.suptitle(title + "\nrate error ω_m − ω; thick: MPCA, thin: MOIC", fontsize=9)
    fig.tight_layout()
    path = directory / f"{cid}_rates.png"
    fig.savefig(path, dpi=90)
    plt.close(fig)
    written.append(path)

    names = runs[0][1]["surface_names"]
    limits = runs[0][1]["limits_rad"]
    ncol = 2
    nrow = math.ceil(len(names) / ncol)
    fig, axes = plt.subplots(nrow, ncol, figsize=(10, 2.2 * nrow + 0.8), sharex=True, squeeze=False)
    for i, name in enumerate(names):
        ax = axes[i // ncol][i % ncol]
        for label, s, met, lw in runs:
            ax.plot(s["t"], np.degrees(s["deflection"][:, i]), lw=lw, color="k" if label == "MPCA" else "tab:red",
                    label=label)
        lo, hi = (math.degrees(v) for v in limits[i])
        ax.set_title(f"{name.replace('_', ' ')}  (limits {lo:g}..{hi:g} deg)", fontsize=8)
        ax.set_ylabel("δ [deg]", fontsize=8)
        ax.grid(True, alpha=0.3)
    for j in range(len(names), nrow * ncol):
        axes[j // ncol][j % ncol].set_visible(False)
    axes[0][0].legend(loc="upper right", fontsize=7)
    for ax in axes[-1]:
        ax.set_xlabel("t [s]")
    fig.suptitle(title + "\nsurface deflections; thick: MPCA, thin: MOIC", fontsize=9)
    fig.tight_layout()
    path = directory / f"{cid}_surfaces.png"
    fig.savefig(path, dpi=90)
    plt.close(fig)
    written.append(path)
    return written


def source_state() -> dict:
    """The code the numbers came from: git commit and whether the working tree differs (None outside git)."""
    import hashlib
    import subprocess
    root = Path(__file__).resolve().parent.parent
    try:
        head = subprocess.run(["git", "rev-parse", "HEAD"], cwd=root, capture_output=True, text=True, timeout=10)
        diff = subprocess.run(["git", "diff", "HEAD"], cwd=root, capture_output=True, timeout=10)
    except (OSError, subprocess.SubprocessError):
        return {"commit": None, "dirty": None}
    if head.returncode:
        return {"commit": None, "dirty": None}
    return {"commit": head.stdout.strip(), "dirty": bool(diff.stdout),
            "diff_sha256": hashlib.sha256(diff.stdout).hexdigest()[:16] if diff.stdout else None}


# ---- command line ---------------------------------------------------------------------------------------------------
def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog=PROG, description="Run the paper's 14 cases (Tables 1 and 2) with MOIC and MPCA and compare with the "
                               "paper's numbers. Prints the Markdown table on stdout; progress on stderr.")
    p.add_argument("--cases", metavar="ID,ID,...",
                   help=f"comma-separated subset of {', '.join(SCENARIO_IDS)} (default: all 14)")
    p.add_argument("--duration", type=float, metavar="SECONDS",
                   help="simulated time per run in s (default: the scenario's, 50 s)")
    p.add_argument("--allocators", metavar="NAME,NAME,...", default=",".join(METHODS),
                   help=f"allocators to run, from {', '.join(METHODS)}; mpca and moic always (the paper's "
                        "comparison and the targets): the others are extra columns (default: all)")
    p.add_argument("--jobs", type=int, default=2, metavar="N",
                   help="parallel worker processes (default: %(default)s; 1 = run in this process)")
    p.add_argument("--json", type=Path, metavar="FILE", help="write the results as JSON (rates rad/s)")
    p.add_argument("--md", type=Path, metavar="FILE", help="write the Markdown tables")
    p.add_argument("--plots", type=Path, metavar="DIR", help="write PNG plots per case into DIR (created)")
    p.add_argument("--vehicle", type=Path, metavar="FILE.toml", help="base vehicle file (default: x40a.toml)")
    p.add_argument("--predict-flow-angles", action="store_true",
                   help="the demand predictor also propagates alpha and beta (default: off, the paper's theta held)")
    return p


def main(argv: list[str] | None = None) -> int:
    try:
        args = build_parser().parse_args(argv)
    except SystemExit as exit_:
        return exit_.code if isinstance(exit_.code, int) else (0 if exit_.code is None else 2)

    def usage(msg: str) -> int:
        print(f"{PROG}: error: {msg}", file=sys.stderr)
        return 2

    cases = list(SCENARIO_IDS) if not args.cases else [c.strip() for c in args.cases.split(",") if c.strip()]
    unknown = [c for c in cases if c not in SCENARIOS]
    if unknown or not cases:
        return usage(f"unknown case(s) {', '.join(unknown) or '(none given)'}; known: {', '.join(SCENARIO_IDS)}")
    cases = list(dict.fromkeys(cases))
    chosen = [m.strip() for m in args.allocators.split(",") if m.strip()]
    unknown = [m for m in chosen if m not in METHODS]
    if unknown:
        return usage(f"--allocators: unknown {', '.join(unknown)}; known: {', '.join(METHODS)}")
    if not {"mpca", "moic"} <= set(chosen):
        return usage("--allocators must include mpca and moic (the tables compare them)")
    methods = tuple(m for m in METHODS if m in chosen)
    if args.duration is not None and not (math.isfinite(args.duration) and args.duration >= SAMPLE_PERIOD_S):
        return usage(f"--duration {args.duration:g}: must be at least one 0.02 s step")
    if args.jobs < 1:
        return usage(f"--jobs {args.jobs}: must be ≥ 1")
    try:
        vehicle = load_vehicle() if args.vehicle is None else load_vehicle(args.vehicle)
    except (VehicleFileError, OSError, UnicodeDecodeError) as err:
        return usage(f"bad vehicle file: {err}")
    for target in (args.json, args.md):
        if target is not None and not target.parent.exists():
            return usage(f"{target}: directory {target.parent} does not exist")

    if args.plots is not None:
        try:
            args.plots.mkdir(parents=True, exist_ok=True)
        except OSError as err:
            return usage(f"--plots {args.plots}: {err.strerror or err}")
    t0 = time.perf_counter()
    pool = ProcessPoolExecutor(max_workers=args.jobs) if args.jobs > 1 else None
    try:
        results = run_all(cases, pool, args.duration, None if args.vehicle is None else str(args.vehicle),
                          args.predict_flow_angles, args.plots is not None, methods=methods)
        runs_wall = time.perf_counter() - t0
        rows = build_cases(cases, results, vehicle, methods)
        verdict = verdicts(rows)
        plot_files: list[Path] = []
        if args.plots is not None:
            jobs = [(cid, results[(cid, "mpca")], results[(cid, "moic")]) for cid in cases]
            calls = [(cid, a["series"], b["series"], args.plots, a["metrics"], b["metrics"]) for cid, a, b in jobs]
            if pool is None:
                for call in calls:
                    plot_files += plot_case(*call)
            else:
                for files in pool.map(plot_case, *zip(*calls)):
                    plot_files += files
    finally:
        if pool is not None:
            pool.shutdown()
    wall = time.perf_counter() - t0

    duration = "scenario durations (50 s)" if args.duration is None else f"{args.duration:g} s per run"
    config = {"cases": cases, "allocators": list(methods), "duration": duration, "duration_s": args.duration,
              "jobs": args.jobs,
              "vehicle": vehicle.name if args.vehicle is None else str(args.vehicle),
              "predict_flow_angles": args.predict_flow_angles, "wall_s": wall, "runs_wall_s": runs_wall,
              "cpu_count": os.cpu_count(), "source": source_state()}
    md = markdown(rows, config, verdict, vehicle)
    if args.json is not None:
        doc = {"config": config, "wall_s": wall, "cases": rows, "targets": verdict}
        args.json.write_text(json.dumps(doc, indent=1, allow_nan=False, default=finite_or_none) + "\n")
    if args.md is not None:
        args.md.write_text(md)

    print(md)
    written = [p for p in (args.json, args.md) if p is not None]
    if written or plot_files:
        print(f"wrote {', '.join(map(str, written))}" + (f"{'; ' if written else ''}{len(plot_files)} plots in "
                                                          f"{args.plots}" if plot_files else ""))
    print(f"wall: {wall:.1f} s in all ({runs_wall:.1f} s running the {len(methods) * len(cases)} runs with "
          f"{args.jobs} jobs)")
    a, b = verdict["mpca_below_moic_and_bounded"], verdict["tail_moic_10x_or_unstable"]
    for name, v in (("MPCA below MOIC (MSE, max error) and bounded", a),
                    (f"tail failures: MOIC >= {TAIL_RATIO_TARGET:g}x MPCA MSE or unstable", b)):
        print(f"TARGET {'HOLDS' if v['holds'] else 'FAILS'}: {name}"
              + ("" if v["holds"] else f" -- failing: {', '.join(v['failing'])}"))
    errors = [f"{k[0]} {k[1]}" for k, r in results.items() if "error" in r["metrics"]]
    if errors:
        print(f"{PROG}: {len(errors)} run(s) raised: {', '.join(errors)}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
