#!/usr/bin/env python3
"""MPCA, MOIC and WLS flying JSBSim's F-22 and T-38 (``--fdm jsbsim``), fast and slow actuators, with and without
a failure: a short table like the paper's Tables 1-2, and a plot of the slow failure cases.

::

    python tools/jsbsim_table.py --md out/jsbsim.md --json out/jsbsim.json --plot docs/jsbsim_failures.png
    python tools/jsbsim_table.py --duration 10 --aircraft f22 --jobs 2

Cases per aircraft (``schemas/vehicles/<aircraft>.toml``): actuators fast = the paper's Table 1 case 1 (ζ 0.7;
ωn W 20, T 12, B 10 rad/s) or slow = case 2 (0.7; 12, 8, 5), times no failure or the aircraft's failure scenario
(``schemas/scenarios/f22_elevator_lock.toml``: the elevator locked at its trim; ``t38_aileron_lock.toml``: the
left aileron locked at +5 deg), each from a trimmed start (``mpca.sim_client.jsbsim_fdm``) under the 50 s rate command
of ``mpca.sim_client.command``. Each (case, allocator) is one task of a process pool (``--jobs``, default 2).

Metrics as in the paper's tables: pitch-rate error ω_m − ω, MSE in (rad/s)² and max in rad/s; a run is
"unstable" when a body rate leaves ±3 rad/s (it stops there). Verdict per case: MPCA's pitch-rate MSE below
MOIC's and WLS's, and every run bounded; a case where that does not hold is marked so, never hidden.

Outputs: ``--md`` (the table, also printed), ``--json`` (``{"config": ..., "cases": [{"aircraft", "actuators",
"failure", "mpca": {metrics}, "moic": ..., "wls": ..., "verdict": {...}}]}``, metrics as ``mpca.sim_client.report``
writes them), ``--plot`` (pitch-rate error of the three allocators in the slow failure case of each aircraft, and
the surface that takes over). Exit 0 once written; 1 if a run raised; 2 for bad arguments.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import replace
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from mpca.schemas.vehicle import load_vehicle  # noqa: E402  (first: one BLAS thread before numpy loads)
import numpy as np  # noqa: E402
from mpca.sim_client.report import finite_or_none, run_case  # noqa: E402
from mpca.sim_client.scenarios import get_scenario, load_scenario_file  # noqa: E402

PROG = "jsbsim_table"
AIRCRAFT = {"f22": ("schemas/vehicles/f22.toml", "schemas/scenarios/f22_elevator_lock.toml", "tvc"),
            "t38": ("schemas/vehicles/t38.toml", "schemas/scenarios/t38_aileron_lock.toml", "right_aileron")}
ACTUATORS = {"fast": "T1-1", "slow": "T1-2"}      # the paper's Table 1 cases whose ζ and ωn the runs take
METHODS = ("mpca", "moic", "wls")


def scenario_for(aircraft: str, actuators: str, failure: bool):
    """The case's scenario: the actuators of ``ACTUATORS[actuators]``, the failures of the aircraft's file or none."""
    vehicle_file, failure_file, _ = AIRCRAFT[aircraft]
    vehicle = load_vehicle(ROOT / vehicle_file)
    base = get_scenario(ACTUATORS[actuators])
    failures = load_scenario_file(ROOT / failure_file, vehicle).failures if failure else ()
    return vehicle, replace(base, id=f"{aircraft}-{actuators}-{'failure' if failure else 'nominal'}",
                            failures=failures, description="")


def run_task(aircraft: str, actuators: str, failure: bool, method: str, duration_s: float | None) -> dict:
    """One run in a worker process: the metrics (and, for the slow failure cases, the arrays the plot needs)."""
    key = {"aircraft": aircraft, "actuators": actuators, "failure": failure, "method": method}
    try:
        vehicle, scenario = scenario_for(aircraft, actuators, failure)
        rep = run_case(scenario, method, duration_s, vehicle, fdm="jsbsim")
        series = rep.series() if (failure and actuators == "slow") else None
        metrics = {**rep.to_json(), "alpha_range_deg": [float(np.degrees(rep.result.alpha.min())),
                                                         float(np.degrees(rep.result.alpha.max()))]}
        return {**key, "metrics": metrics, "series": series, "start": rep.fdm_start}
    except Exception as err:   # reported per run; the others go on
        return {**key, "metrics": {"error": f"{type(err).__name__}: {err}"}, "series": None, "start": ""}


def tasks(aircraft: list[str]) -> list[tuple]:
    return [(a, act, fail, m) for a in aircraft for fail in (True, False) for act in ("slow", "fast")
            for m in METHODS]


def verdict(row: dict) -> dict:
    """MPCA below MOIC and WLS on pitch-rate MSE, and every run bounded (None: a run raised)."""
    mets = [row[m] for m in METHODS]
    if any("error" in m for m in mets):
        return {"mpca_lowest": None, "all_bounded": None}
    unstable = [m for m in METHODS if row[m]["unstable"]]
    lowest = not row["mpca"]["unstable"] and all(row[m]["unstable"] or row["mpca"]["mse"] < row[m]["mse"]
                                                 for m in METHODS[1:])
    return {"mpca_lowest": lowest, "all_bounded": not unstable, "unstable": unstable}


def build_rows(results: list[dict]) -> list[dict]:
    rows: dict[tuple, dict] = {}
    for res in results:
        key = (res["aircraft"], res["actuators"], res["failure"])
        row = rows.setdefault(key, {"aircraft": key[0], "actuators": key[1], "failure": key[2]})
        row[res["method"]] = res["metrics"]
        row.setdefault("start", res["start"])
    out = [rows[k] for k in sorted(rows, key=lambda k: (k[0], not k[2], k[1] != "slow"))]
    for row in out:
        row["verdict"] = verdict(row)
    return out


def _cell(met: dict, key: str) -> str:
    if "error" in met:
        return "error"
    text = f"{met[key]:.3g}"
    return f"unstable at {met['unstable_time_s']:.1f} s ({text})" if met["unstable"] else text


def _alpha(met: dict) -> str:
    return "—" if "error" in met else "{:.0f}..{:.0f}".format(*met["alpha_range_deg"])


def _ratio(row: dict, method: str) -> str:
    a, b = row[method], row["mpca"]
    if "error" in a or "error" in b or b["unstable"] or a["unstable"]:
        return "—"
    return f"{a['mse'] / b['mse']:.3g}×"


def markdown(rows: list[dict], duration_s: float | None) -> str:
    failures = {"f22": "elevator locked at trim", "t38": "left aileron locked +5°"}
    lines = [f"JSBSim aircraft, {duration_s or 50:g} s of the rate command from a trimmed start; pitch-rate error "
             "ω_m − ω, MSE in (rad/s)², max in rad/s. Actuators (ζ; ωn W, T, B): fast 0.7; 20, 12, 10, "
             "slow 0.7; 12, 8, 5.", "",
             "| aircraft | actuators | failure | MSE MPCA | MSE MOIC | MSE WLS | MOIC/MPCA | WLS/MPCA | max MPCA | "
             "max MOIC | max WLS | α range MPCA / MOIC / WLS (deg) | MPCA lowest, all bounded |",
             "|---|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---|---|"]
    for r in rows:
        v = r["verdict"]
        judged = ("error" if v["mpca_lowest"] is None else
                  ("yes" if v["mpca_lowest"] else "**no**") + ", " +
                  ("yes" if v["all_bounded"] else f"**no: {', '.join(v['unstable']).upper()} unstable**"))
        lines.append(f"| {r['aircraft'].upper()} | {r['actuators']} | {failures[r['aircraft']] if r['failure'] else 'none'} | "
                     + " | ".join(_cell(r[m], "mse") for m in METHODS) + " | "
                     + " | ".join(_ratio(r, m) for m in METHODS[1:]) + " | "
                     + " | ".join(_cell(r[m], "max_err") for m in METHODS) + " | "
                     + " / ".join(_alpha(r[m]) for m in METHODS) + f" | {judged} |")
    starts = sorted({r["start"] for r in rows if r.get("start")})
    return "\n".join(lines + [""] + [f"- {s}" for s in starts]) + "\n"


def plot(results: list[dict], path: Path) -> None:
    """Slow actuators with the failure: pitch-rate error per allocator (top) and the surface that takes over."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    chosen = [a for a in AIRCRAFT if any(r["series"] and r["aircraft"] == a for r in results)]
    fig, axes = plt.subplots(2, len(chosen), figsize=(6.5 * len(chosen), 6.5), squeeze=False, sharex="col")
    style = {"mpca": ("k", 2.0), "moic": ("tab:red", 0.9), "wls": ("tab:blue", 0.9)}
    for col, aircraft in enumerate(chosen):
        surface = AIRCRAFT[aircraft][2]
        for res in (r for r in results if r["series"] and r["aircraft"] == aircraft):
            s, (color, lw) = res["series"], style[res["method"]]
            met = res["metrics"]
            label = res["method"].upper() + (f" (unstable at {met['unstable_time_s']:.1f} s)" if met.get("unstable")
                                             else f", MSE {met['mse']:.2g}")
            axes[0][col].plot(s["t"], np.degrees(s["error"][:, 1]), color=color, lw=lw, label=label)
            i = s["surface_names"].index(surface)
            axes[1][col].plot(s["t"], np.degrees(s["deflection"][:, i]), color=color, lw=lw)
        axes[0][col].set_title({"f22": "F-22, slow actuators, elevator locked: TVC takes pitch",
                                "t38": "T-38, slow actuators, left aileron locked at +5°"}[aircraft], fontsize=9)
        axes[0][col].set_ylabel("pitch rate error [deg/s]")
        axes[1][col].set_ylabel(f"{surface.replace('_', ' ')} [deg]")
        axes[1][col].set_xlabel("t [s]")
        axes[0][col].legend(fontsize=8, loc="upper right")
        for ax in axes[:, col]:
            ax.grid(True, alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog=PROG, description=__doc__.split("\n\n")[0])
    p.add_argument("--aircraft", default=",".join(AIRCRAFT), help="comma-separated subset of %(default)s")
    p.add_argument("--duration", type=float, help="simulated seconds per run (default: the command's 50 s)")
    p.add_argument("--jobs", type=int, default=2, help="worker processes (default %(default)s: a 2-core machine)")
    p.add_argument("--md", type=Path, help="write the Markdown table here")
    p.add_argument("--json", type=Path, help="write the results here")
    p.add_argument("--plot", type=Path, help="write the slow-failure figure here (PNG)")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    aircraft = [a.strip() for a in args.aircraft.split(",") if a.strip()]
    bad = [a for a in aircraft if a not in AIRCRAFT]
    if bad or not aircraft or args.jobs < 1 or (args.duration is not None and not args.duration >= 0.02):
        print(f"{PROG}: error: --aircraft from {', '.join(AIRCRAFT)}, --jobs ≥ 1, --duration ≥ 0.02 s",
              file=sys.stderr)
        return 2
    t0 = time.perf_counter()
    todo = tasks(aircraft)
    with ProcessPoolExecutor(max_workers=args.jobs) as pool:
        results = list(pool.map(run_task, *zip(*todo), [args.duration] * len(todo)))
    rows = build_rows(results)
    text = markdown(rows, args.duration)
    print(text)
    if args.md:
        args.md.write_text(text, encoding="utf-8")
    if args.json:
        config = {"aircraft": aircraft, "duration_s": args.duration, "methods": METHODS, "actuators": ACTUATORS,
                  "wall_s": time.perf_counter() - t0}
        args.json.write_text(json.dumps({"config": config, "cases": rows}, indent=2, default=finite_or_none) + "\n")
    if args.plot:
        plot(results, args.plot)
    errors = [r for r in results if "error" in r["metrics"]]
    for r in errors:
        print(f"{PROG}: {r['aircraft']} {r['actuators']} {r['method']}: {r['metrics']['error']}", file=sys.stderr)
    return 1 if errors else 0


if __name__ == "__main__":
    sys.exit(main())
