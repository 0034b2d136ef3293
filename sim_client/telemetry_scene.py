"""What the Rerun telemetry shows and where: entity paths, series styles, the 3D vehicle, and the blueprint.

Everything here is static (logged once, before the first step) or pure; the per-step columns are sent by
:mod:`mpca.sim_client.telemetry`. Plots are in degrees (deg/s, deg/s², deg) and milliseconds, the units a GNC engineer
reads; the recording itself is only for viewing, the numbers of record stay in ``RunResult`` (SI, rad).

Entity paths (``<s>`` is each surface's name from the vehicle file, e.g. ``right_flap``)::

    rates/{p,q,r}              Scalars [command ω_cmd, reference model ω_m, actual ω]      deg/s, per step
    errors/{p,q,r}             Scalars [ω_m − ω]                                           deg/s, per step
    accel/{p,q,r}              Scalars [demand y_des, achieved G·δ]                        deg/s², per step
    accel/unallocated          Scalars [p, q, r] of y_des − G·δ̂ as the allocator reports it deg/s², per step
    surfaces/<s>               Scalars [command, actual deflection]                        deg, per step
    surfaces/<s>/limits        Measurements: the allocator's position limits as a band     deg, per step
    timing/compute             Scalars [allocator compute time, loop's call time]          ms, per step
    timing/budget              Scalars [step budget]                                       ms, per step
    timing/method              StateChange: mpca / moic / hold (or the link's reason)      on change
    events                     TextLog: run start, failures, method and status changes, instability
    world                      ViewCoordinates FRD (north-east-down world)                 static
    world/vehicle              Transform3D: attitude quaternion                            per step
    world/vehicle/body         Boxes3D: fuselage, wing, fins                               static
    world/vehicle/surfaces/<s> Transform3D: the surface's hinge (position and mount)       static
    world/vehicle/surfaces/<s>/plate         Transform3D: rotation about the hinge by δ             per step
    world/vehicle/surfaces/<s>/plate/shape   Boxes3D: the plate (static shape; its colour is logged at t = 0
                               and turns red when the surface fails)

Body axes are x forward, y right, z down; a positive deflection turns the trailing edge down (z+), except the
speed brake, which opens upward. The geometry is a sketch of an X-40A-class vehicle scaled by the vehicle's
span, not a model of it; surfaces whose names the sketch does not know are drawn in a row behind the body.

``rerun`` is imported inside the functions that need it, so that ``mpca-sim`` without ``--rerun`` does not load it.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

__all__ = ["AXES", "SurfaceMount", "surface_mounts", "per_step_paths", "log_static", "blueprint",
           "HEALTHY_RGB", "FAILED_RGB"]

AXES = ("p", "q", "r")
AXIS_NAMES = {"p": "roll rate p", "q": "pitch rate q", "r": "yaw rate r"}
HEALTHY_RGB = (70, 130, 220)
FAILED_RGB = (230, 40, 40)
_LINE_RGB = {"command": (150, 150, 150), "reference": (60, 170, 80), "actual": (230, 120, 30)}
_XYZ_RGB = ((220, 60, 60), (60, 170, 80), (60, 110, 230))


@dataclass(frozen=True)
class SurfaceMount:
    """Where a surface is hinged on the sketch: hinge point (m, body axes), mount rotation about x (rad), plate
    half sizes and centre in the hinge frame (the plate trails the hinge along −x), and the deflection sign."""

    hinge: tuple[float, float, float]
    roll_rad: float
    half_sizes: tuple[float, float, float]
    centre: tuple[float, float, float]
    sign: float = 1.0

    def quaternion_xyzw(self) -> list[float]:
        """The static mount rotation (about body x) as a quaternion."""
        return [math.sin(self.roll_rad / 2), 0.0, 0.0, math.cos(self.roll_rad / 2)]


def surface_mounts(names: list[str], span_m: float) -> list[SurfaceMount]:
    """The sketch's mount for each surface, in the vehicle's order (unknown names: a row behind the body)."""
    s = span_m / 3.66   # the sketch is drawn for the default vehicle's 3.66 m span
    known = {
        "right_flap": SurfaceMount((-2.1 * s, 1.15 * s, 0.15 * s), 0.0, (0.22 * s, 0.45 * s, 0.03 * s),
                                   (-0.22 * s, 0.0, 0.0)),
        "left_flap": SurfaceMount((-2.1 * s, -1.15 * s, 0.15 * s), 0.0, (0.22 * s, 0.45 * s, 0.03 * s),
                                  (-0.22 * s, 0.0, 0.0)),
        "right_tail": SurfaceMount((-2.6 * s, 0.35 * s, -0.4 * s), math.radians(-50.0),
                                   (0.3 * s, 0.45 * s, 0.03 * s), (-0.2 * s, 0.45 * s, 0.0)),
        "left_tail": SurfaceMount((-2.6 * s, -0.35 * s, -0.4 * s), math.radians(-130.0),
                                  (0.3 * s, 0.45 * s, 0.03 * s), (-0.2 * s, 0.45 * s, 0.0)),
        "body_flap": SurfaceMount((-3.3 * s, 0.0, 0.35 * s), 0.0, (0.25 * s, 0.4 * s, 0.03 * s),
                                  (-0.25 * s, 0.0, 0.0)),
        "speed_brake": SurfaceMount((-2.6 * s, 0.0, -0.42 * s), 0.0, (0.3 * s, 0.3 * s, 0.03 * s),
                                    (-0.3 * s, 0.0, 0.0), sign=-1.0),
    }
    mounts, spare = [], 0
    for name in names:
        if name in known:
            mounts.append(known[name])
        else:
            y = (spare - 1.0) * 0.6 * s
            spare += 1
            mounts.append(SurfaceMount((-3.8 * s, y, 0.0), 0.0, (0.2 * s, 0.25 * s, 0.03 * s), (-0.2 * s, 0.0, 0.0)))
    return mounts


def per_step_paths(surface_names: list[str]) -> list[str]:
    """The entities that get exactly one row per simulated step (tests count their rows)."""
    return ([f"rates/{a}" for a in AXES] + [f"errors/{a}" for a in AXES] + [f"accel/{a}" for a in AXES]
            + ["accel/unallocated", "timing/compute", "timing/budget", "world/vehicle"]
            + [f"surfaces/{n}" for n in surface_names] + [f"surfaces/{n}/limits" for n in surface_names]
            + [f"world/vehicle/surfaces/{n}/plate" for n in surface_names])


def log_static(rec, surface_names: list[str], span_m: float) -> None:
    """Series names and colours, and the 3D scene's fixed parts (logged once, static) on ``rec``, a
    ``rerun.RecordingStream``."""
    import rerun as rr
    for a in AXES:
        rec.log(f"rates/{a}", rr.SeriesLines(names=[f"{a} command", f"{a} reference model", f"{a} actual"],
                                             colors=[_LINE_RGB["command"], _LINE_RGB["reference"],
                                                     _LINE_RGB["actual"]], widths=[1.0, 1.5, 1.5]), static=True)
        rec.log(f"errors/{a}", rr.SeriesLines(names=[f"{a} error ω_m − ω"], colors=[_XYZ_RGB[AXES.index(a)]]),
                static=True)
        rec.log(f"accel/{a}", rr.SeriesLines(names=[f"{a} demand y_des", f"{a} achieved G·δ"],
                                             colors=[_LINE_RGB["command"], _LINE_RGB["actual"]]), static=True)
    rec.log("accel/unallocated", rr.SeriesLines(names=[f"{a} unallocated" for a in AXES], colors=list(_XYZ_RGB)),
            static=True)
    for name in surface_names:
        rec.log(f"surfaces/{name}", rr.SeriesLines(names=[f"{name} command", f"{name} actual"],
                                                   colors=[_LINE_RGB["command"], _LINE_RGB["actual"]]),
                static=True)
        rec.log(f"surfaces/{name}/limits", rr.Measurements.from_fields(names=[f"{name} limits (band)"],
                                                                       colors=[(120, 120, 140)], widths=[0.0]),
                static=True)
    rec.log("timing/compute", rr.SeriesLines(names=["allocator compute", "loop call"],
                                             colors=[(60, 110, 230), (150, 150, 150)]), static=True)
    rec.log("timing/budget", rr.SeriesLines(names=["budget"], colors=[(230, 40, 40)], widths=[2.0]), static=True)

    rec.log("world", rr.ViewCoordinates.FRD, static=True)
    s = span_m / 3.66
    rec.log("world/vehicle/body", rr.Boxes3D(
        half_sizes=[[3.3 * s, 0.45 * s, 0.4 * s], [0.9 * s, 1.6 * s, 0.05 * s]],
        centers=[[0.0, 0.0, 0.0], [-1.2 * s, 0.0, 0.15 * s]],
        colors=[(180, 180, 185), (205, 205, 210)], fill_mode="solid"), static=True)
    rec.log("world/vehicle/axes", rr.Arrows3D(origins=np.zeros((3, 3)), vectors=np.diag([4.5, 2.2, 1.5]) * s,
                                              colors=list(_XYZ_RGB)), static=True)
    for name, mount in zip(surface_names, surface_mounts(surface_names, span_m)):
        rec.log(f"world/vehicle/surfaces/{name}",
                rr.Transform3D(translation=mount.hinge, quaternion=mount.quaternion_xyzw()), static=True)
        rec.log(f"world/vehicle/surfaces/{name}/plate/shape",
                rr.Boxes3D(half_sizes=[mount.half_sizes], centers=[mount.centre], fill_mode="solid",
                           labels=[name], show_labels=False), static=True)


def _series(origin: str, name: str, **kwargs):
    import rerun.blueprint as rrb
    return rrb.TimeSeriesView(origin=origin, name=name, plot_legend=rrb.PlotLegend(visible=True), **kwargs)


def blueprint(surface_names: list[str]):
    """The layout the viewer opens on (a ``rerun.blueprint.Blueprint``): rates, errors and accelerations on the
    left, the surfaces below them, the 3D vehicle, timing, method and events on the right; the time panel on
    ``sim_time``, following the newest data."""
    import rerun.blueprint as rrb
    rates = rrb.Horizontal(*[_series(f"rates/{a}", f"{AXIS_NAMES[a]} (deg/s)") for a in AXES], name="Body rates")
    errors = _series("errors", "Rate errors ω_m − ω (deg/s)")
    accel = rrb.Tabs(*[_series(f"accel/{a}", f"{a}: y_des vs achieved (deg/s²)") for a in AXES],
                     _series("accel/unallocated", "Unallocated (deg/s²)"), name="Acceleration", active_tab=1)
    surfaces = rrb.Grid(*[_series(f"surfaces/{n}", f"{n} (deg)") for n in surface_names], grid_columns=3,
                        name="Surfaces")
    left = rrb.Vertical(rates, rrb.Horizontal(errors, accel, name="Errors and acceleration"), surfaces,
                        row_shares=[1.0, 1.0, 2.0])
    scene = rrb.Spatial3DView(origin="world", name="Vehicle attitude and surfaces",
                              eye_controls=rrb.EyeControls3D(position=[-6.5, -6.0, -3.5], look_target=[-1.0, 0, 0],
                                                             eye_up=[0.0, 0.0, -1.0]))
    timing = _series("timing", "Compute time per step vs budget (ms)",
                     contents=["timing/compute", "timing/budget"])
    method = rrb.StateTimelineView(origin="timing/method", name="Method (MPCA / MOIC fallback / hold)")
    events = rrb.TextLogView(origin="events", name="Events",
                             columns=rrb.TextLogColumns(timeline_columns=["sim_time"],
                                                        text_log_columns=["loglevel", "body"]),
                             format_options=rrb.TextLogFormat(monospace_body=False))
    right = rrb.Vertical(scene, timing, method, events, row_shares=[3.0, 1.5, 0.6, 1.5])
    return rrb.Blueprint(rrb.Horizontal(left, right, column_shares=[3.0, 2.0]),
                         rrb.BlueprintPanel(state="collapsed"), rrb.SelectionPanel(state="collapsed"),
                         rrb.TimePanel(timeline="sim_time", play_state="following", state="collapsed"))
