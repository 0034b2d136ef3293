#!/usr/bin/env python3
"""Reproduce the paper's Tables 1 and 2 (Luo et al., AIAA JGCD 2007): every case with MOIC and MPCA, in-process,
and beside them the static peers (weighted pseudo-inverse with redistribution, active-set WLS).

::

    python tools/reproduce_tables.py --json tables.json --md tables.md --plots plots/
    python tools/reproduce_tables.py --cases T1-3,T2-6 --duration 10 --jobs 2
    python tools/reproduce_tables.py --cases T1-1,T2-6 --allocators mpca,moic,wls

Each (case, allocator) run is one task of a ``ProcessPoolExecutor`` (``--jobs``, default 2: the dev machine has
two cores). Runs are deterministic; only the timing fields change between runs. The file is split by job:
running, judging, Markdown, plots, command line.

Outputs:

* ``--json``: ``{"config": {...}, "wall_s": ..., "cases": [{"id": "T1-1", "description": ..., "tail_failure": bool,
  "moic": {...}, "mpca": {...}, "pinv": {...}, "wls": {...}, "paper": {...}, "ratios": {...}, "targets": {...}},
  ...], "targets": {...}}`` (``pinv``/``wls`` when run: ``--allocators``, default all four).
  ``moic``/``mpca``/``pinv``/``wls`` are the metrics objects of ``mpca.sim_client.report`` (``mse``, ``max_err``, ``roll_max``,
  ``yaw_max``, ``unstable`` — rates in rad/s, MSE in (rad/s)² — plus ``wall_s``, ``steps``, compute times, the
  solver/saturation diagnostics and ``chatter``, the command smoothness of ``mpca.sim_client.chatter``); a run that raised
  has ``{"error": "..."}`` instead. With ``--plots``, the ``--command-plots`` cases also have ``mpca_before``: MPCA
  with ``effectiveness_drift_correction`` off and the 0.1 % refresh of then, the behaviour before it (the "before"
  of the command plots).
* ``--md``: Markdown, one table per paper table: our pitch-rate MSE and max error for both allocators, the paper's,
  the MOIC/MPCA ratios (ours and the paper's) and the command travel / surface travel of both, side by side; a table
  of the command smoothness (MPCA and MOIC side by side); a table of the other numbers (roll/yaw, compute time, wall
  time, solver statuses, saturation); the static peers' columns next to MPCA's and MOIC's; one target line per case
  and the verdicts. The same Markdown is printed on stdout at the end.
* ``--plots DIR``: per case ``<id>_rates.png`` (pitch and roll rate error vs time, deg/s; MPCA thick, MOIC thin, as
  the paper's Figs. 5, 6, 8, 10, 12) and ``<id>_surfaces.png`` (the six deflections, deg; cf. Figs. 7, 9, 11, 13, 14);
  for the ``--command-plots`` cases (default T1-2, T2-6) ``<id>_commands.png``: one surface's command and deflection,
  before and after the G-drift correction, over the 2 s around the largest command jump before it.

Targets, checked per case and reported, never hidden:

* MPCA below MOIC on pitch-rate MSE and on max error, and MPCA bounded. A MOIC run that went unstable counts as
  worse than a bounded MPCA run (its metrics cover only the steps before it stopped, so the numbers alone would not
  say so).
* Tail-failure cases (a failed surface of group "tail"): MOIC's pitch-rate MSE ≥ 10× MPCA's, or MOIC unstable.
* MPCA's commands smooth: command travel ≤ 1.5× the surfaces' travel, and on every surface < 1 % of the steps
  reverse the command by more than 0.1 deg.
* Over all the cases run: MPCA's worst pitch-rate MSE within 2× its best.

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
from mpca.service.allocation.settings import MPCASettings
from mpca.service.allocator import METHOD_LABELS
from mpca.sim_client.chatter import REVERSAL_DEG
from mpca.sim_client.report import finite_or_none, run_case
from mpca.sim_client.scenarios import PAPER_RESULTS, SCENARIO_IDS, SCENARIOS

PROG = "reproduce_tables"
METHODS = METHOD_LABELS  # MPCA first: the longer runs start first, which balances the pool
PEERS = ("pinv", "wls")                    # static peers of MOIC: extra columns, no targets
BEFORE = "mpca_before"                     # MPCA as before the G-drift correction: the command plots' "before"
VARIANTS = {BEFORE: ("mpca", MPCASettings(effectiveness_drift_correction=False, effectiveness_refresh_change=1e-3))}
COMMAND_PLOT_CASES = ("T1-2", "T2-6")
TAIL_RATIO_TARGET = 10.0
TRAVEL_RATIO_TARGET = 1.5       # command travel / surface travel, overall
REVERSAL_SHARE_TARGET = 0.01    # share of steps reversing a command by > 0.1 deg, on every surface
MSE_SPREAD_TARGET = 2.0         # MPCA's worst pitch-rate MSE over its best, over the cases run
PLOT_WINDOW_S = 2.0             # the command plots' zoom


# ---- running --------------------------------------------------------------------------------------------------------
def run_task(case_id: str, method: str, duration_s: float | None, vehicle_path: str | None,
             predict_flow_angles: bool, want_series: bool) -> dict:
    """One (case, allocator) run in a worker process: picklable dict with the metrics (and arrays for plots).
    ``method``: an allocator, or a key of VARIANTS (an allocator with its settings)."""
    allocator, settings = VARIANTS.get(method, (method, None))
    try:
        base = load_vehicle() if vehicle_path is None else load_vehicle(vehicle_path)
        rep = run_case(SCENARIOS[case_id], allocator, duration_s, base, predict_flow_angles, settings=settings)
        return {"id": case_id, "method": method, "metrics": rep.to_json(),
                "series": rep.series() if want_series else None}
    except Exception as err:  # reported per run; the other runs go on
        return {"id": case_id, "method": method, "metrics": {"error": f"{type(err).__name__}: {err}"},
                "series": None}


def _progress_line(res: dict, done: int, total: int) -> str:
    met = res["metrics"]
    if "error" in met:
        text = f"ERROR {met['error']}"
    else:
        text = (f"{met['wall_s']:6.2f} s wall, {met['steps']} steps, pitch MSE {met['mse']:.3g}"
                + (f", UNSTABLE at {met['unstable_time_s']:.2f} s" if met["unstable"] else ""))
    return f"[{done:2d}/{total}] {res['id']:5s} {res['method']:4s} {text}"


def run_all(cases: list[str], pool: ProcessPoolExecutor | None, duration_s, vehicle_path, predict_flow_angles: bool,
            want_series: bool, log=sys.stderr, methods=METHODS, extra: tuple = ()) -> dict:
    """{(id, method): task result}, run on ``pool`` (None: in this process); progress lines on ``log``.
    ``extra``: more (id, method) tasks, e.g. the VARIANTS the command plots need."""
    tasks = [(c, m) for m in methods for c in cases] + list(extra)
    out: dict = {}
    args = (duration_s, vehicle_path, predict_flow_angles, want_series)
    if pool is None:
        results = (run_task(c, m, *args) for c, m in tasks)
    else:
        results = (f.result() for f in as_completed([pool.submit(run_task, c, m, *args) for c, m in tasks]))
    for res in results:
        out[(res["id"], res["method"])] = res
        print(_progress_line(res, len(out), len(tasks)), file=log, flush=True)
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


def is_smooth(met: dict) -> bool:
    """Command travel ≤ 1.5× the surfaces' and < 1 % of steps reversing a command by > 0.1 deg on every surface."""
    chatter = met["chatter"]
    ratio = chatter["overall"]["travel_ratio"]
    return bool(ratio is not None and ratio <= TRAVEL_RATIO_TARGET
                and all(s["reversal_share"] < REVERSAL_SHARE_TARGET for s in chatter["surfaces"].values()))


def judge(mpca: dict, moic: dict, tail: bool) -> dict:
    """The checks for one case; each entry True/False (None: a run is missing)."""
    if "error" in mpca or "error" in moic:
        return {"mse_lower": None, "max_err_lower": None, "mpca_bounded": None,
                "tail_ratio": None if tail else "n/a", "mpca_smooth": None}
    bounded = not mpca["unstable"]

    def lower(key: str) -> bool:
        if not bounded:
            return False
        return bool(moic["unstable"] or mpca[key] < moic[key])

    t = {"mse_lower": lower("mse"), "max_err_lower": lower("max_err"), "mpca_bounded": bounded,
         "tail_ratio": "n/a", "mpca_smooth": is_smooth(mpca)}
    if tail:
        ratio = _ratio(moic["mse"], mpca["mse"])
        t["tail_ratio"] = bool(moic["unstable"] or (ratio is not None and ratio >= TAIL_RATIO_TARGET))
    return t


def _paper_row(cid: str) -> dict | None:
    paper = PAPER_RESULTS.get(cid)
    if paper is None:
        return None
    return {"mpca_mse": paper.mpca_mse, "moic_mse": paper.moic_mse, "mpca_max_err": paper.mpca_max_error,
            "moic_max_err": paper.moic_max_error, "moic_unstable": paper.moic_unstable,
            "ratio_mse": _ratio(paper.moic_mse, paper.mpca_mse),
            "ratio_max_err": _ratio(paper.moic_max_error, paper.mpca_max_error)}


def build_cases(cases: list[str], results: dict, vehicle, methods=METHODS) -> list[dict]:
    rows = []
    for cid in cases:
        mpca, moic = results[(cid, "mpca")]["metrics"], results[(cid, "moic")]["metrics"]
        tail = is_tail_failure(cid, vehicle)
        ok = "error" not in mpca and "error" not in moic
        row = {"id": cid, "description": SCENARIOS[cid].description, "tail_failure": tail, "moic": moic,
               "mpca": mpca,
               "ratios": {"mse": finite_or_none(_ratio(moic["mse"], mpca["mse"])) if ok else None,
                          "max_err": finite_or_none(_ratio(moic["max_err"], mpca["max_err"])) if ok else None},
               "targets": judge(mpca, moic, tail)}
        for extra in PEERS + (BEFORE,):
            if (cid, extra) in results and (extra in methods or extra == BEFORE):
                row[extra] = results[(cid, extra)]["metrics"]
        if _paper_row(cid) is not None:
            row["paper"] = _paper_row(cid)
        rows.append(row)
    return rows


def _failing(rows: list[dict], *keys: str) -> list[str]:
    return [r["id"] for r in rows if not all(r["targets"][k] is True for k in keys)]


def mse_spread(rows: list[dict]) -> dict:
    """MPCA's worst pitch-rate MSE over its best, over the bounded runs."""
    mse = {r["id"]: r["mpca"]["mse"] for r in rows if "error" not in r["mpca"] and not r["mpca"]["unstable"]}
    if not mse:
        return {"holds": None, "ratio": None, "best": None, "worst": None, "cases": 0}
    best, worst = min(mse, key=mse.get), max(mse, key=mse.get)
    ratio = mse[worst] / mse[best] if mse[best] > 0 else math.inf
    bounded = len(mse) == len(rows)
    return {"holds": bool(bounded and ratio <= MSE_SPREAD_TARGET), "ratio": finite_or_none(ratio), "best": best,
            "worst": worst, "cases": len(rows)}


def verdicts(rows: list[dict]) -> dict:
    """The tracking and smoothness targets over all the cases run: holds + the failing case ids."""
    fail_a = _failing(rows, "mse_lower", "max_err_lower", "mpca_bounded")
    tail_rows = [r for r in rows if r["tail_failure"]]
    fail_b = _failing(tail_rows, "tail_ratio")
    fail_c = _failing(rows, "mpca_smooth")
    return {"mpca_below_moic_and_bounded": {"holds": not fail_a, "failing": fail_a, "cases": len(rows)},
            "tail_moic_10x_or_unstable": {"holds": not fail_b, "failing": fail_b, "cases": len(tail_rows)},
            "mpca_commands_smooth": {"holds": not fail_c, "failing": fail_c, "cases": len(rows)},
            "mpca_mse_within_2x": mse_spread(rows)}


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


def _num(met: dict, key: str) -> str:
    return "error" if "error" in met else _g(met[key])


def _compute(met: dict) -> str:
    return "error" if "error" in met else f"{met['compute_p50_ms']:.2f}/{met['compute_p99_ms']:.2f}"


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
    return f"{sc.zeta:g}; {sc.omega_n_wing:g}, {sc.omega_n_tail:g}, {sc.omega_n_body:g}"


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


def _travel(met: dict) -> str:
    if "error" in met:
        return "error"
    ratio = met["chatter"]["overall"]["travel_ratio"]
    return "—" if ratio is None else f"{ratio:.2f}"


def _reversals(met: dict) -> str:
    if "error" in met:
        return "error"
    o = met["chatter"]["overall"]
    worst = o["reversal_worst_surface"]
    share = 100 * o["reversal_share"]
    return (f"{share:.2f}%" if share < 1 else f"{share:.1f}%") + (f" ({worst.replace('_', ' ')})" if worst else "")


def _jump(met: dict) -> str:
    return "error" if "error" in met else f"{met['chatter']['overall']['max_jump_deg']:.2g}"


def _high_frequency(met: dict) -> str:
    if "error" in met:
        return "error"
    share = met["chatter"]["overall"]["high_frequency_share"]
    return "—" if share is None else f"{100 * share:.0f}%"


def _source_text(src: dict | None) -> str:
    if not src or not src.get("commit"):
        return "unknown"
    text = f"commit {src['commit'][:10]}"
    return text + (f" + uncommitted changes (diff sha256 {src['diff_sha256']})" if src.get("dirty") else "")


def _header(rows: list[dict], config: dict) -> list[str]:
    peers = ", with the static peers)" if any(p in r for r in rows for p in PEERS) else ")"
    return ["# Paper Tables 1 and 2, reproduced (MOIC vs MPCA" + peers, "",
            f"Vehicle `{config['vehicle']}`; {config['duration']}; predictor flow angles "
            f"{'propagated' if config['predict_flow_angles'] else 'held (paper)'}; {config['jobs']} parallel jobs; "
            f"whole run {config['wall_s']:.1f} s wall. Code: {_source_text(config.get('source'))}.", "",
            "Ours: pitch-rate error ω_m − ω, MSE in (rad/s)², max error in rad/s. "
            "Paper: as printed (another vehicle, units not stated; its √MSE exceeds its max error), "
            "so compare the **MOIC/MPCA ratios**, not the values. "
            "`unstable@t` = a body rate left ±3 rad/s at t (the value in brackets covers the steps before). "
            "Travel = command travel / surface travel (1 = the command goes where the surface goes).", ""]


def _paper_tables(rows: list[dict], vehicle) -> list[str]:
    lines = []
    tables = (("Table 1 (nominal)", [r for r in rows if r["id"].startswith("T1")]),
              ("Table 2 (failures)", [r for r in rows if r["id"].startswith("T2")]))
    for title, trs in tables:
        if not trs:
            continue
        lines += [f"## {title}", "",
                  "| case | ζ; ωn W, T, B | failure | MSE MPCA | MSE MOIC | ratio | paper MSE MPCA | paper MSE MOIC "
                  "| paper ratio | max MPCA | max MOIC | ratio | paper max MPCA | paper max MOIC | paper ratio "
                  "| travel MPCA | travel MOIC |",
                  "|---|---|---|" + "---:|" * 14]
        for r in trs:
            lines.append(f"| {r['id']} | {_short(SCENARIOS[r['id']])} | {_failure_text(r['id'], vehicle)} "
                         f"| {_ours(r['mpca'], 'mse')} | {_ours(r['moic'], 'mse')} | {_our_ratio(r, 'mse')} "
                         f"| {_paper(r, 'mse', 'mpca')} | {_paper(r, 'mse', 'moic')} | {_paper_ratio(r, 'mse')} "
                         f"| {_ours(r['mpca'], 'max_err')} | {_ours(r['moic'], 'max_err')} "
                         f"| {_our_ratio(r, 'max_err')} | {_paper(r, 'max_err', 'mpca')} "
                         f"| {_paper(r, 'max_err', 'moic')} | {_paper_ratio(r, 'max_err')} "
                         f"| {_travel(r['mpca'])} | {_travel(r['moic'])} |")
        lines.append("")
    return lines


def _smoothness_table(rows: list[dict]) -> list[str]:
    lines = ["## Command smoothness (MPCA and MOIC side by side)", "",
             "Travel = command travel / surface travel over all surfaces; jump = the largest command change in one "
             f"step, deg (the 60 deg/s rate limit allows 1.2); reversals = share of steps that reverse a command by "
             f"more than {REVERSAL_DEG:g} deg, on the worst surface (named); > 5 Hz = share of the command's "
             "variation (Σ Δc²) above 5 Hz, above every actuator's bandwidth (`sim_client/chatter.py`).", "",
             "| case | travel MPCA | travel MOIC | jump MPCA | jump MOIC | reversals MPCA | reversals MOIC "
             "| > 5 Hz MPCA | > 5 Hz MOIC |",
             "|---|" + "---:|" * 8]
    for r in rows:
        a, b = r["mpca"], r["moic"]
        lines.append(f"| {r['id']} | {_travel(a)} | {_travel(b)} | {_jump(a)} | {_jump(b)} | {_reversals(a)} "
                     f"| {_reversals(b)} | {_high_frequency(a)} | {_high_frequency(b)} |")
    return lines + [""]


def _other_table(rows: list[dict]) -> list[str]:
    lines = ["## Other numbers", "",
             "Roll/yaw max error in rad/s; compute = allocator step time p50/p99 in ms; wall = the whole run in s "
             "(with the other jobs running alongside); solver = MPCA steps not SOLVED (held = no usable solution, "
             "last command held), max iterations of a step; saturation = the most-saturated surface's share of "
             "steps.", "",
             "| case | roll max MPCA | roll max MOIC | yaw max MPCA | yaw max MOIC | compute MPCA | compute MOIC "
             "| wall MPCA | wall MOIC | steps MPCA/MOIC | MPCA solver | sat. MPCA | sat. MOIC |",
             "|---|" + "---:|" * 9 + "---|---|---|"]
    for r in rows:
        a, b = r["mpca"], r["moic"]
        steps = "—" if "error" in a or "error" in b else f"{a['steps']}/{b['steps']}"
        lines.append(f"| {r['id']} | {_num(a, 'roll_max')} | {_num(b, 'roll_max')} | {_num(a, 'yaw_max')} "
                     f"| {_num(b, 'yaw_max')} | {_compute(a)} | {_compute(b)} | {_num(a, 'wall_s')} "
                     f"| {_num(b, 'wall_s')} | {steps} | {_diag(a)} | {_sat(a)} | {_sat(b)} |")
    return lines


def _peers_table(rows: list[dict]) -> list[str]:
    peers = [p for p in PEERS if any(p in r for r in rows)]
    if not peers:
        return []
    names = ["mpca", "moic"] + peers
    heads = [n.upper() for n in names]
    columns = (("MSE", lambda m: _ours(m, "mse")), ("max", lambda m: _ours(m, "max_err")),
               ("roll max", lambda m: _num(m, "roll_max")), ("yaw max", lambda m: _num(m, "yaw_max")),
               ("compute", _compute))
    lines = ["", "## Static peers beside MOIC and MPCA", "",
             "The same runs' pitch-rate MSE ((rad/s)²) and max error (rad/s), roll and yaw max error (rad/s) and "
             "compute time p50/p99 (ms) for every allocator run: PINV = weighted pseudo-inverse with "
             "redistribution (PX4-style), WLS = weighted least squares by the active-set method (Härkegård). "
             "Static, like MOIC: they ignore the actuator dynamics.", "",
             "| case | " + " | ".join(f"{c} {h}" for c, _ in columns for h in heads) + " |",
             "|---|" + "---:|" * (len(columns) * len(names))]
    for r in rows:
        mets = [r.get(n, {"error": "not run"}) for n in names]
        lines.append(f"| {r['id']} | " + " | ".join(fmt(m) for _, fmt in columns for m in mets) + " |")
    return lines


def _target_lines(rows: list[dict]) -> list[str]:
    lines = ["", "## Targets per case", ""]
    for r in rows:
        t = r["targets"]
        line = (f"- {r['id']}: MPCA < MOIC on pitch MSE {_pf(t['mse_lower'])} ({_our_ratio(r, 'mse')}); "
                f"on max error {_pf(t['max_err_lower'])} ({_our_ratio(r, 'max_err')}); "
                f"MPCA bounded {_pf(t['mpca_bounded'])}; MPCA commands smooth {_pf(t['mpca_smooth'])} "
                f"(travel {_travel(r['mpca'])}, reversals {_reversals(r['mpca'])})")
        if r["tail_failure"]:
            line += (f"; tail failure: MOIC ≥ {TAIL_RATIO_TARGET:g}× MPCA's MSE or unstable "
                     f"{_pf(t['tail_ratio'])} ({_our_ratio(r, 'mse')})")
        for k, met in (("MPCA", r["mpca"]), ("MOIC", r["moic"])):
            if "error" in met:
                line += f"; {k} run raised: {met['error']}"
        lines.append(line)
    return lines


def verdict_texts(verdict: dict) -> list[tuple[str, bool | None, str]]:
    """(what, holds, detail) for each verdict: the Markdown and the TARGET lines say the same."""
    a, b = verdict["mpca_below_moic_and_bounded"], verdict["tail_moic_10x_or_unstable"]
    c, d = verdict["mpca_commands_smooth"], verdict["mpca_mse_within_2x"]

    def failing(v: dict) -> str:
        return "" if v["holds"] else f"failing: {', '.join(v['failing'])}"
    spread = "" if d["ratio"] is None else f"{d['ratio']:.2f}× ({d['best']} best, {d['worst']} worst)"
    return [(f"MPCA below MOIC on pitch-rate MSE and max error, MPCA bounded ({a['cases']} cases)", a["holds"],
             failing(a)),
            (f"tail failures: MOIC ≥ {TAIL_RATIO_TARGET:g}× MPCA's pitch-rate MSE or unstable ({b['cases']} cases)",
             b["holds"], failing(b) if b["cases"] else "no tail-failure case run"),
            (f"MPCA commands smooth: travel ≤ {TRAVEL_RATIO_TARGET:g}× the surfaces', < "
             f"{100 * REVERSAL_SHARE_TARGET:g} % reversals on every surface ({c['cases']} cases)", c["holds"],
             failing(c)),
            (f"MPCA's pitch-rate MSE within {MSE_SPREAD_TARGET:g}× from best to worst ({d['cases']} cases)",
             d["holds"], spread)]


def markdown(rows: list[dict], config: dict, verdict: dict, vehicle) -> str:
    lines = (_header(rows, config) + _paper_tables(rows, vehicle) + _smoothness_table(rows) + _other_table(rows)
             + _peers_table(rows) + _target_lines(rows) + ["", "## Verdict", ""])
    for what, holds, detail in verdict_texts(verdict):
        state = {True: "**HOLDS**", False: "**FAILS**", None: "**NO RESULT**"}[holds]
        lines.append(f"- {what}: {state}" + (f" ({detail})" if detail else ""))
    return "\n".join(lines + [""])


# ---- plots ----------------------------------------------------------------------------------------------------------
def _pyplot():
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    return plt


def _save(fig, path: Path, title: str) -> Path:
    fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    _pyplot().close(fig)
    return path


def _rates_figure(cid: str, runs: list, directory: Path) -> Path:
    import numpy as np
    fig, axes = _pyplot().subplots(2, 1, figsize=(9, 6), sharex=True)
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
    return _save(fig, directory / f"{cid}_rates.png",
                 f"{cid}: {SCENARIOS[cid].description}\nrate error ω_m − ω; thick: MPCA, thin: MOIC")


def _surfaces_figure(cid: str, runs: list, directory: Path) -> Path:
    import numpy as np
    names, limits = runs[0][1]["surface_names"], runs[0][1]["limits_rad"]
    ncol = 2
    nrow = math.ceil(len(names) / ncol)
    fig, axes = _pyplot().subplots(nrow, ncol, figsize=(10, 2.2 * nrow + 0.8), sharex=True, squeeze=False)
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
    return _save(fig, directory / f"{cid}_surfaces.png",
                 f"{cid}: {SCENARIOS[cid].description}\nsurface deflections; thick: MPCA, thin: MOIC")


def plot_case(cid: str, mpca: dict | None, moic: dict | None, directory: Path, mpca_met: dict, moic_met: dict
              ) -> list[Path]:
    """The case's two figures; returns the files written. ``mpca``/``moic``: ``CaseReport.series()`` dicts."""
    runs = [(name, s, met, lw) for name, s, met, lw in (("MPCA", mpca, mpca_met, 2.2), ("MOIC", moic, moic_met, 0.8))
            if s is not None]
    if not runs:
        return []
    return [_rates_figure(cid, runs, directory), _surfaces_figure(cid, runs, directory)]


def command_window(before: dict, surface: int) -> tuple[int, int]:
    """Rows of the PLOT_WINDOW_S around the largest command jump of ``surface`` in the ``before`` series."""
    import numpy as np
    command = before["command"][:, surface]
    n = len(command)
    half = int(round(PLOT_WINDOW_S / 2 / SAMPLE_PERIOD_S))
    centre = int(np.argmax(np.abs(np.diff(command)))) if n > 1 else 0
    start = min(max(centre - half, 0), max(n - 2 * half, 0))
    return start, min(start + 2 * half, n)


def plot_commands(cid: str, before: dict | None, after: dict | None, directory: Path, before_met: dict,
                  after_met: dict) -> list[Path]:
    """``<id>_commands.png``: one surface's command (steps) and deflection, before | after, over the same window.
    The surface: the one whose commands reversed most often before."""
    import numpy as np
    if before is None or after is None or "error" in before_met:
        return []
    names = before["surface_names"]
    worst = before_met["chatter"]["overall"]["reversal_worst_surface"] or names[0]
    j = names.index(worst)
    rows = slice(*command_window(before, j))
    fig, axes = _pyplot().subplots(1, 2, figsize=(11, 3.6), sharey=True)
    for ax, label, s, met in ((axes[0], "before (G-drift correction off)", before, before_met),
                              (axes[1], "after", after, after_met)):
        t = s["t"][rows]
        ax.step(t, np.degrees(s["command"][rows, j]), where="post", lw=0.9, color="tab:red", label="command")
        ax.plot(t, np.degrees(s["deflection"][rows, j]), lw=2.2, color="k", label="deflection")
        sc = met["chatter"]["surfaces"][worst]
        travel = "—" if sc["travel_ratio"] is None else f"{sc['travel_ratio']:.2f}×"
        ax.set_title(f"{label}: travel {travel} the surface's, max jump "
                     f"{sc['max_jump_deg']:.2f} deg, reversals {100 * sc['reversal_share']:.1f}% of steps",
                     fontsize=8)
        ax.set_xlabel("t [s]")
        ax.grid(True, alpha=0.3)
    axes[0].set_ylabel(f"{worst.replace('_', ' ')} [deg]")
    axes[0].legend(loc="best", fontsize=8)
    return [_save(fig, directory / f"{cid}_commands.png",
                  f"{cid}: {SCENARIOS[cid].description}\nMPCA command (held over each step) and surface deflection; "
                  f"travel, jump and reversals over the whole run")]


def make_plots(cases: list[str], results: dict, directory: Path, pool, command_cases: list[str]) -> list[Path]:
    """All the figures, on ``pool`` when given."""
    calls = [(plot_case, cid, results[(cid, "mpca")], results[(cid, "moic")]) for cid in cases]
    calls += [(plot_commands, cid, results[(cid, BEFORE)], results[(cid, "mpca")]) for cid in command_cases]
    jobs = [(fn, cid, a["series"], b["series"], directory, a["metrics"], b["metrics"]) for fn, cid, a, b in calls]
    if pool is None:
        return [p for fn, *args in jobs for p in fn(*args)]
    futures = [pool.submit(fn, *args) for fn, *args in jobs]
    return [p for f in futures for p in f.result()]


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
    p.add_argument("--command-plots", metavar="ID,ID,...", default=",".join(COMMAND_PLOT_CASES),
                   help="with --plots: cases (of those run) whose MPCA command is drawn before and after the G-drift "
                        "correction, one more MPCA run each (default: %(default)s; '' for none)")
    p.add_argument("--vehicle", type=Path, metavar="FILE.toml", help="base vehicle file (default: x40a.toml)")
    p.add_argument("--hold-flow-angles", action="store_true",
                   help="the demand predictor holds alpha and beta over the horizon, as the paper does (default: "
                        "off, they are propagated from the predicted rates)")
    return p


class UsageError(Exception):
    """Bad arguments: one line on stderr, exit 2."""


def _id_list(text: str | None, default: list[str], what: str) -> list[str]:
    ids = default if text is None else [c.strip() for c in text.split(",") if c.strip()]
    unknown = [c for c in ids if c not in SCENARIOS]
    if unknown:
        raise UsageError(f"{what}: unknown case(s) {', '.join(unknown)}; known: {', '.join(SCENARIO_IDS)}")
    return list(dict.fromkeys(ids))


def check_arguments(args) -> tuple[list[str], tuple, object, list[str]]:
    """(cases, methods, vehicle, command-plot cases) from the parsed arguments; raises UsageError."""
    cases = _id_list(args.cases or None, list(SCENARIO_IDS), "--cases")
    if not cases:
        raise UsageError(f"--cases: none given; known: {', '.join(SCENARIO_IDS)}")
    chosen = [m.strip() for m in args.allocators.split(",") if m.strip()]
    unknown = [m for m in chosen if m not in METHODS]
    if unknown:
        raise UsageError(f"--allocators: unknown {', '.join(unknown)}; known: {', '.join(METHODS)}")
    if not {"mpca", "moic"} <= set(chosen):
        raise UsageError("--allocators must include mpca and moic (the tables compare them)")
    if args.duration is not None and not (math.isfinite(args.duration) and args.duration >= SAMPLE_PERIOD_S):
        raise UsageError(f"--duration {args.duration:g}: must be at least one {SAMPLE_PERIOD_S:g} s step")
    if args.jobs < 1:
        raise UsageError(f"--jobs {args.jobs}: must be ≥ 1")
    try:
        vehicle = load_vehicle() if args.vehicle is None else load_vehicle(args.vehicle)
    except (VehicleFileError, OSError, UnicodeDecodeError) as err:
        raise UsageError(f"bad vehicle file: {err}") from err
    for target in (args.json, args.md):
        if target is not None and not target.parent.exists():
            raise UsageError(f"{target}: directory {target.parent} does not exist")
    command_cases = _id_list(args.command_plots, [], "--command-plots") if args.plots is not None else []
    if args.plots is not None:
        try:
            args.plots.mkdir(parents=True, exist_ok=True)
        except OSError as err:
            raise UsageError(f"--plots {args.plots}: {err.strerror or err}") from err
    return cases, tuple(m for m in METHODS if m in chosen), vehicle, [c for c in command_cases if c in cases]


def execute(args, cases: list[str], methods: tuple, vehicle, command_cases: list[str]) -> dict:
    """Run everything, judge it, draw the plots; the pieces the outputs are made of."""
    t0 = time.perf_counter()
    pool = ProcessPoolExecutor(max_workers=args.jobs) if args.jobs > 1 else None
    try:
        results = run_all(cases, pool, args.duration, None if args.vehicle is None else str(args.vehicle),
                          not args.hold_flow_angles, args.plots is not None, methods=methods,
                          extra=tuple((c, BEFORE) for c in command_cases))
        runs_wall = time.perf_counter() - t0
        rows = build_cases(cases, results, vehicle, methods)
        plots = [] if args.plots is None else make_plots(cases, results, args.plots, pool, command_cases)
    finally:
        if pool is not None:
            pool.shutdown()
    duration = "scenario durations (50 s)" if args.duration is None else f"{args.duration:g} s per run"
    config = {"cases": cases, "allocators": list(methods), "duration": duration, "duration_s": args.duration,
              "jobs": args.jobs, "vehicle": vehicle.name if args.vehicle is None else str(args.vehicle),
              "predict_flow_angles": not args.hold_flow_angles, "wall_s": time.perf_counter() - t0,
              "runs_wall_s": runs_wall, "cpu_count": os.cpu_count(), "source": source_state()}
    return {"results": results, "rows": rows, "verdict": verdicts(rows), "plots": plots, "config": config}


def write_outputs(args, out: dict, md: str) -> list[Path]:
    """The --json and --md files; returns those written."""
    if args.json is not None:
        doc = {"config": out["config"], "wall_s": out["config"]["wall_s"], "cases": out["rows"],
               "targets": out["verdict"]}
        args.json.write_text(json.dumps(doc, indent=1, allow_nan=False, default=finite_or_none) + "\n")
    if args.md is not None:
        args.md.write_text(md)
    return [p for p in (args.json, args.md) if p is not None]


def print_summary(args, out: dict, md: str, written: list[Path], runs: int) -> int:
    """Markdown, files, wall time and one TARGET line per verdict on stdout; the exit status."""
    print(md)
    plots = out["plots"]
    if written or plots:
        print(f"wrote {', '.join(map(str, written))}" + (f"{'; ' if written else ''}{len(plots)} plots in "
                                                          f"{args.plots}" if plots else ""))
    config = out["config"]
    print(f"wall: {config['wall_s']:.1f} s in all ({config['runs_wall_s']:.1f} s running the {runs} runs with "
          f"{args.jobs} jobs)")
    for what, holds, detail in verdict_texts(out["verdict"]):
        state = {True: "HOLDS", False: "FAILS", None: "NO RESULT"}[holds]
        print(f"TARGET {state}: {what}" + (f" -- {detail}" if detail else ""))
    errors = [f"{k[0]} {k[1]}" for k, r in out["results"].items() if "error" in r["metrics"]]
    if errors:
        print(f"{PROG}: {len(errors)} run(s) raised: {', '.join(errors)}", file=sys.stderr)
        return 1
    return 0


def main(argv: list[str] | None = None) -> int:
    try:
        args = build_parser().parse_args(argv)
    except SystemExit as exit_:
        return exit_.code if isinstance(exit_.code, int) else (0 if exit_.code is None else 2)
    try:
        cases, methods, vehicle, command_cases = check_arguments(args)
    except UsageError as err:
        print(f"{PROG}: error: {err}", file=sys.stderr)
        return 2
    out = execute(args, cases, methods, vehicle, command_cases)
    md = markdown(out["rows"], out["config"], out["verdict"], vehicle)
    written = write_outputs(args, out, md)
    return print_summary(args, out, md, written, len(out["results"]))


if __name__ == "__main__":
    sys.exit(main())
