#!/usr/bin/env python3
"""The numbers of a JSBSim vehicle file that JSBSim itself defines, identified at the file's trim condition.

::

    python tools/jsbsim_derive.py schemas/vehicles/f22.toml

A vehicle file with a ``[jsbsim]`` section still carries the linear model the rest of the project reads: mass and
inertia, geometry, the flight condition, base derivatives (``[aero]``, what ``--fdm analytic`` flies as a linear
stand-in of the aircraft) and each surface's ``cl/cm/cn_per_rad`` (``Vehicle.effectiveness()``: the allocator's
warm-up and the trim direction). This tool trims the JSBSim model (``mpca.sim_client.jsbsim_fdm``) and prints those
values as TOML lines to paste, each marked with where it came from:

* mass, inertia (JSBSim's mass balance: empty weight, point masses and fuel), S, b, c̄ (the model's metrics);
* q̄, V, α at the trim;
* surface derivatives from the identified G at the trim: [L M N]/δ = J G, divided by q̄ S b (or c̄);
* base derivatives by central differences of JSBSim's aerodynamic moments (about the CG) and forces over β, p, q,
  r and α at the trim (each point placed with ``JSBSimFDM.place``), non-dimensionalised as ``mpca.sim_client.aero``
  reads them (rates by b/2V or c̄/2V).
"""
from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402
from mpca.schemas.vehicle import VehicleFileError, load_vehicle  # noqa: E402
from mpca.schemas.contract import SAMPLE_PERIOD_S  # noqa: E402
from mpca.sim_client.jsbsim_fdm import FT, PSF, JSBSimFDM, inertia  # noqa: E402

PROG = "jsbsim_derive"
LB = 0.45359237                  # kg per lb
SLUG_FT2 = 1.3558179483314004    # kg m² per slug ft²
LBF_FT = 1.3558179483314004      # N m per lbf ft
LBF = 4.4482216152605            # N per lbf
STEP = {"beta": 1e-3, "p": 1e-3, "q": 1e-3, "r": 1e-3, "alpha": 1e-3}   # central-difference steps (rad, rad/s)
MOMENTS = ("moments/l-aero-lbsft", "moments/m-aero-lbsft", "moments/n-aero-lbsft")


def _aero_at(fdm: JSBSimFDM, trim: dict, delta: np.ndarray, **offset) -> tuple[np.ndarray, float, float]:
    """Aerodynamic moments about the CG (N m, body axes), side force (N) and lift (N) at the trim plus ``offset``."""
    omega = np.array([offset.get("p", 0.0), offset.get("q", 0.0), offset.get("r", 0.0)])
    fdm.place(trim["alpha_rad"] + offset.get("alpha", 0.0), trim["throttle"], delta,
              beta_rad=offset.get("beta", 0.0), omega=omega)
    ex = fdm.exec
    moments = np.array([ex[p] for p in MOMENTS]) * LBF_FT
    return moments, ex["forces/fwy-aero-lbs"] * LBF, ex["forces/fwz-aero-lbs"] * LBF   # JSBSim: wind z = lift


def _central(fdm, trim, delta, name: str) -> tuple[np.ndarray, float, float]:
    """d(moments, side force, lift)/d(name) by central differences."""
    h = STEP[name]
    plus, minus = _aero_at(fdm, trim, delta, **{name: h}), _aero_at(fdm, trim, delta, **{name: -h})
    return tuple((a - b) / (2 * h) for a, b in zip(plus, minus))


def derive(vehicle) -> dict[str, dict[str, float]]:
    """The values by section (SI, degrees for angles), as the vehicle file holds them."""
    fdm = JSBSimFDM(vehicle, SAMPLE_PERIOD_S, 20)
    try:
        delta = fdm.initial_deflection()
        ident = fdm.identify(delta, np.ones(vehicle.m))
        ex, trim = fdm.exec, fdm.trim_state
        jac = inertia(ex) * SLUG_FT2
        area, span, chord = ex["metrics/Sw-sqft"] * FT ** 2, ex["metrics/bw-ft"] * FT, ex["metrics/cbarw-ft"] * FT
        qbar, speed = ex["aero/qbar-psf"] * PSF, ex["velocities/vt-fps"] * FT
        qs, bv, cv = qbar * area, span / (2 * speed), chord / (2 * speed)
        out = {"mass": {"mass_kg": ex["inertia/weight-lbs"] * LB, "ixx_kg_m2": jac[0, 0], "iyy_kg_m2": jac[1, 1],
                        "izz_kg_m2": jac[2, 2], "ixz_kg_m2": -jac[0, 2]},
               "geometry": {"span_m": span, "area_m2": area, "chord_m": chord},
               "flight_condition": {"dynamic_pressure_pa": qbar, "speed_m_s": speed,
                                    "alpha_deg": math.degrees(trim["alpha_rad"])}}
        moment = jac @ ident.effectiveness
        for i, s in enumerate(vehicle.surfaces):
            out[f"surface {s.name}"] = {"cl_per_rad": moment[0, i] / (qs * span),
                                        "cm_per_rad": moment[1, i] / (qs * chord),
                                        "cn_per_rad": moment[2, i] / (qs * span)}
        d = {name: _central(fdm, trim, delta, name) for name in STEP}
        out["aero"] = {"cm_alpha": d["alpha"][0][1] / (qs * chord), "cm_q": d["q"][0][1] / (qs * chord * cv),
                       "cl_beta": d["beta"][0][0] / (qs * span), "cl_p": d["p"][0][0] / (qs * span * bv),
                       "cl_r": d["r"][0][0] / (qs * span * bv), "cn_beta": d["beta"][0][2] / (qs * span),
                       "cn_r": d["r"][0][2] / (qs * span * bv), "cn_p": d["p"][0][2] / (qs * span * bv),
                       "cy_beta": d["beta"][1] / qs, "cl_alpha_lift": d["alpha"][2] / qs}
        out["trim (not in the file)"] = {"throttle": trim["throttle"], "mach": ex["velocities/mach"],
                                         **{f"{s.name}_deg": math.degrees(x) for s, x in zip(vehicle.surfaces, delta)}}
        return out
    finally:
        fdm.close()


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog=PROG, description=__doc__.split("\n\n")[0])
    p.add_argument("vehicle", type=Path, help="a vehicle file with a [jsbsim] section")
    args = p.parse_args(argv)
    try:
        vehicle = load_vehicle(args.vehicle)
    except VehicleFileError as err:
        print(f"{PROG}: error: {err}", file=sys.stderr)
        return 2
    if vehicle.jsbsim is None:
        print(f"{PROG}: error: {args.vehicle} has no [jsbsim] section", file=sys.stderr)
        return 2
    source = f"JSBSim {vehicle.jsbsim.model} at the trim, tools/jsbsim_derive.py"
    for section, values in derive(vehicle).items():
        print(f"[{section}]")
        for key, value in values.items():
            print(f"{key} = {value:.6g}    # {source}")
        print()
    return 0


if __name__ == "__main__":
    sys.exit(main())
