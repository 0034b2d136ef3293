"""``mpca-sim``: run one closed-loop case (a paper table case or a scenario file) and print its summary.

::

    mpca-sim --scenario T1-3 --allocator mpca
    mpca-sim --scenario T2-6 --allocator moic --duration 20 --json out.json
    mpca-sim --scenario-file my_case.toml --vehicle my_vehicle.toml --allocator mpca

The run is in-process: the allocator is ``Allocator(scenario_vehicle(scenario, base_vehicle), method)``, driven by
``mpca.sim_client.loop.run``. The summary gives the pitch-rate MSE and max error, the roll and yaw max errors (rad/s,
deg/s in brackets), whether the run went unstable (a body rate beyond ±3 rad/s), the allocator's compute time per
step (p50/p99, ms), the solver statuses, surface saturation, how smooth the commands are (``mpca.sim_client.chatter``),
the wall time and the number of steps. ``--json``
writes the metrics object described in ``mpca.sim_client.report``. ``--rerun MODE`` sends live telemetry to the Rerun
viewer (``off``, ``save=FILE``, ``connect[=URL]``, ``serve[=PORT]``, ``spawn[=PORT]``; see ``mpca.sim_client.telemetry``);
the summary then says where it went and what logging cost per step.

Exit codes: 0 done (also for an unstable run: that is a result, not an error); 2 bad usage, an unknown scenario id,
or a scenario or vehicle file that cannot be used (one line on stderr, no traceback); 130 interrupted.

``--allocator`` takes its choices from :data:`ALLOCATORS`: the in-process methods and the two transports to a
running ``mpca-allocator`` (zenoh, mavlink).
"""
from __future__ import annotations

import argparse
import contextlib
import json
import math
import sys
import time
from pathlib import Path

from mpca.schemas.contract import SAMPLE_PERIOD_S
from mpca.schemas.vehicle import DEFAULT_VEHICLE, VehicleFileError
from mpca.service import realtime
from mpca.service.allocation.settings import MPCASettings, TrackingSolver
from mpca.service.zenoh_session import DEFAULT_ENDPOINT
from mpca.sim_client.chatter import chatter_line
from mpca.sim_client.fdm import FDM_NAMES
from mpca.sim_client.report import CaseReport, deg, load_base_vehicle, run_case
from mpca.sim_client.rerun_sink import DEFAULT_CONNECT_URL, DEFAULT_PORT, RerunMode, TelemetryError, parse_rerun_mode
from mpca.sim_client.scenarios import SCENARIO_IDS, SCENARIOS, ScenarioFileError, get_scenario, load_scenario_file

PROG = "mpca-sim"

# name -> one-line help. Each is run by ``_run``; add the transport clients here when they exist.
ALLOCATORS: dict[str, str] = {
    "mpca": "model-predictive dynamic allocation (paper §III), in-process",
    "moic": "static mixed-optimisation allocation (paper §II, eq. 5), in-process: the baseline",
    "pinv": "weighted pseudo-inverse with redistribution (PX4-style), in-process: a static peer of MOIC",
    "wls": "weighted least squares, active set (Härkegård; Paparazzi wls_alloc), in-process: a static peer",
    "zenoh": "the mpca-allocator daemon over Zenoh (--connect, --id, --clock)",
    "mavlink": "the mpca-allocator daemon over MAVLink 2 on UDP (--mavlink, --clock)",
}


class UsageError(Exception):
    """An error the user can fix: printed as one line, exit code 2."""


def _scenario_list() -> str:
    return "\n".join(f"  {sid:5s} {SCENARIOS[sid].description}" for sid in SCENARIO_IDS)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog=PROG, formatter_class=argparse.RawDescriptionHelpFormatter,
        description="Run one closed-loop case of a vehicle (the X-40A-like reentry vehicle by default, or a JSBSim "
                    "aircraft with --fdm jsbsim) with a control allocator, in-process or through the allocator daemon, "
                    "and print the tracking metrics (the paper's Tables 1 and 2: Luo et al., AIAA JGCD 2007).",
        epilog="scenario ids (--scenario):\n" + _scenario_list() + "\n\n"
               "Metrics: error = reference-model rate minus body rate; MSE in (rad/s)^2, max errors in rad/s "
               "(deg/s in brackets); 'unstable' = a body rate left +-3 rad/s (the run stops there).\n"
               "Exit codes: 0 done (also when unstable), 2 bad usage / unknown scenario / bad file, 130 interrupted.")
    src = p.add_mutually_exclusive_group()   # one of them, except with --fdm jsbsim (default T1-1 there)
    src.add_argument("--scenario", metavar="ID",
                     help="built-in case: T1-1..T1-6 (Table 1, nominal) or T2-1..T2-8 (Table 2, failures); "
                          "list below")
    src.add_argument("--scenario-file", metavar="FILE.toml", type=Path,
                     help="custom scenario file (TOML, layout in sim_client/scenarios.py); surfaces and lock "
                          "positions are checked against the vehicle")
    p.add_argument("--allocator", choices=tuple(ALLOCATORS), default="mpca",
                   help="allocator: " + "; ".join(f"{k} = {v}" for k, v in ALLOCATORS.items())
                        + " (default: %(default)s)")
    z = p.add_argument_group("--allocator zenoh")
    z.add_argument("--connect", default=DEFAULT_ENDPOINT, metavar="ENDPOINT",
                   help="Zenoh endpoint of the allocator (or a router) to connect to (default: %(default)s)")
    z.add_argument("--zenoh-mode", choices=("peer", "client"), default="peer",
                   help="this session's Zenoh mode (default: %(default)s)")
    z.add_argument("--zenoh-config", metavar="FILE", type=Path, default=None,
                   help="a Zenoh configuration file (JSON5: credentials, TLS certificates, ...) under --connect and "
                        "--zenoh-mode; scouting stays off (precedence: service/zenoh_session.py)")
    z.add_argument("--id", default="x40a", help="vehicle id of the allocator's key expressions (default: %(default)s)")
    z.add_argument("--clock", choices=("lockstep", "realtime"), default="lockstep",
                   help="lockstep: wait for each command (deterministic, faster than real time); realtime: "
                        "50 Hz wall clock, a late command is counted and the last one held (default: %(default)s)")
    z.add_argument("--mavlink", default="udpout:127.0.0.1:14560", metavar="udpout:HOST:PORT",
                   help="--allocator mavlink: where the allocator listens (default: %(default)s)")
    z.add_argument("--wait-allocator", type=float, default=10.0, metavar="SECONDS",
                   help="how long to wait for the allocator's liveliness before giving up (default: %(default)s)")
    p.add_argument("--duration", type=float, metavar="SECONDS",
                   help="simulated time in s (default: the scenario's duration_s, 50 s for the built-in cases)")
    p.add_argument("--fdm", choices=FDM_NAMES, default="analytic",
                   help="the truth vehicle: analytic (the project's own model, default) or jsbsim (the JSBSim "
                        "aircraft the vehicle file's [jsbsim] section names, its FCS bypassed, trimmed; without "
                        "--scenario/--scenario-file it flies T1-1's actuators)")
    p.add_argument("--vehicle", type=Path, metavar="FILE.toml",
                   help=f"base vehicle file (default: {DEFAULT_VEHICLE.relative_to(DEFAULT_VEHICLE.parents[2])}); "
                        "the scenario sets its actuators' zeta and omega_n")
    p.add_argument("--json", type=Path, metavar="OUT.json",
                   help="also write the metrics as JSON (rates rad/s, MSE (rad/s)^2, times ms, wall_s in s, steps)")
    p.add_argument("--flow-angles", choices=("predict", "hold"),
                   help="the demand predictor's alpha and beta over the horizon: predict (propagated from the "
                        "predicted rates; the default with --fdm analytic) or hold (the paper's theta held; the "
                        "only choice with --fdm jsbsim); see sim_client/controller.py")
    p.add_argument("--solver", choices=[s.value for s in TrackingSolver], default="osqp",
                   help="--allocator mpca: back end of the tracking QP, osqp or lcp (Lemke, paper §III.E); over a "
                        "transport it is the daemon's --solver (default: %(default)s)")
    p.add_argument("--rerun", type=_rerun_mode, default=RerunMode("off"), metavar="MODE",
                   help="live telemetry in the Rerun viewer: off (default); save=FILE.rrd (a recording to open "
                        "with 'rerun FILE.rrd'); connect[=URL] (a running viewer, default "
                        f"{DEFAULT_CONNECT_URL}); serve[=PORT] (a gRPC server on 127.0.0.1 only, default port "
                        f"{DEFAULT_PORT}, kept up after the run until Ctrl-C); spawn[=PORT] (start the native viewer: "
                        "needs its binary and a display). Entity paths and panels: sim_client/telemetry_scene.py")
    p.add_argument("--no-progress", action="store_true",
                   help="no progress bar (it is shown on stderr only when stderr is a terminal)")
    realtime.add_arguments(p)
    return p


def _rerun_mode(text: str) -> RerunMode:
    try:
        return parse_rerun_mode(text)
    except TelemetryError as err:
        raise argparse.ArgumentTypeError(str(err).removeprefix("--rerun ")) from None


class ProgressBar:
    """A one-line text bar on ``stream``, redrawn in place; ``close`` erases it."""

    def __init__(self, stream, width: int = 30):
        self.stream, self.width, self.t0, self.drawn = stream, width, time.perf_counter(), False

    def __call__(self, t_s: float, duration_s: float) -> None:
        frac = 0.0 if duration_s <= 0 else min(1.0, t_s / duration_s)
        filled = int(round(frac * self.width))
        bar = "#" * filled + "." * (self.width - filled)
        self.stream.write(f"\r[{bar}] {t_s:5.1f}/{duration_s:.1f} s simulated, "
                          f"{time.perf_counter() - self.t0:5.1f} s wall")
        self.stream.flush()
        self.drawn = True

    def close(self) -> None:
        if self.drawn:
            self.stream.write("\r\033[K")
            self.stream.flush()


def _rate(x: float) -> str:
    return f"{x:.3e} rad/s [{deg(x):.4g} deg/s]"


def _mse(x: float) -> str:
    return f"{x:.3e} (rad/s)^2 [{deg(1.0) ** 2 * x:.4g} (deg/s)^2]"


def format_summary(rep: CaseReport) -> str:
    """The human summary of one run (several lines, no trailing newline)."""
    m = rep.result.metrics
    sc = rep.scenario
    lines = [f"scenario    {sc.id}" + (f"  ({sc.description})" if sc.description else ""),
             *([f"fdm         {rep.fdm_start}"] if rep.fdm_start else []),
             f"allocator   {rep.allocator}   duration {rep.duration_s:g} s   flow angles "
             f"{'predicted' if rep.predict_flow_angles else 'held'}"]
    for t_f, f in rep.result.failures:
        lines.append(f"failure     t = {t_f:g} s: {rep.surface_names[f.surface]} {f.kind.name.lower()}"
                     + (f" at {deg(f.position_rad):.3g} deg" if f.kind.name == "LOCKED" else "")
                     + (f" by {f.loss_fraction:g}" if f.kind.name == "LOSS" else ""))
    lines += [f"pitch rate  MSE {_mse(m.pitch_mse)}   max error {_rate(m.pitch_max_error)}",
              f"roll rate   max error {_rate(m.roll_max_error)}",
              f"yaw rate    max error {_rate(m.yaw_max_error)}"]
    if m.unstable:
        lines.append(f"stability   UNSTABLE: a body rate left +-3 rad/s at t = {m.unstable_time_s:.2f} s "
                     f"(metrics cover the {m.steps} steps before)")
    else:
        lines.append("stability   bounded (all body rates within +-3 rad/s)")
    lines.append(f"compute     p50 {m.compute_p50_ms:.3f} ms   p99 {m.compute_p99_ms:.3f} ms per step "
                 f"(allocator call incl. checks: p50 {m.call_p50_ms:.3f} ms, p99 {m.call_p99_ms:.3f} ms)")
    counts = rep.solver.get("status_counts", {})
    held = rep.solver.get("held_steps", 0)
    lines.append("solver      " + ", ".join(f"{v} {k.lower()}" for k, v in counts.items())
                 + f"; {held} held (no usable solution)"
                 + (f"; iterations p50 {rep.solver['iterations_p50']:g}, max {rep.solver['iterations_max']}"
                    if rep.solver.get("iterations_max") is not None else ""))
    sat = []
    for name in rep.surface_names:
        p_, r_ = rep.saturation["position_steps"][name], rep.saturation["rate_steps"][name]
        if p_ or r_:
            sat.append(f"{name} {100 * p_ / max(1, m.steps):.0f}% pos/{100 * r_ / max(1, m.steps):.0f}% rate")
    lines.append("saturation  " + ("; ".join(sat) + " of steps" if sat else "none"))
    lines.append("commands    " + chatter_line(rep.chatter()["overall"]))
    speed = (m.steps * SAMPLE_PERIOD_S) / rep.wall_s if rep.wall_s > 0 else math.inf
    lines.append(f"wall        {rep.wall_s:.2f} s for {m.steps} steps ({speed:.1f}x real time)")
    return "\n".join(lines)


def _connect(args, base, scenario, cleanup: contextlib.ExitStack):
    """The transport link ``--allocator`` names (None in-process); ``cleanup`` closes it (and its session)."""
    from mpca.sim_client.loop import scenario_vehicle
    vehicle = scenario_vehicle(scenario, base)
    if args.allocator == "zenoh":
        from mpca.service.zenoh_session import open_session
        from mpca.sim_client.zenoh_link import ZenohLink
        try:
            session = open_session(args.zenoh_mode, connect=[args.connect], retry_s=args.wait_allocator,
                                   config_file=args.zenoh_config)
        except ValueError as err:   # the config file
            raise UsageError(str(err)) from None
        except Exception as err:   # zenoh's own error type: a bad endpoint
            raise UsageError(f"cannot open a Zenoh session to {args.connect}: {err}") from None
        cleanup.callback(session.close)
        link = ZenohLink(session, vehicle, args.id, clock=args.clock)
        where, hint = f"{args.id!r} alive at {args.connect}", f"mpca-allocator --id {args.id}"
    elif args.allocator == "mavlink":
        from mpca.sim_client.mavlink_link import MavlinkLink
        try:
            link = MavlinkLink(vehicle, args.mavlink, clock=args.clock)
        except ValueError as err:
            raise UsageError(str(err)) from None
        where, hint = f"answered at {args.mavlink}", "mpca-allocator --mavlink udpin:..."
    else:
        return None
    cleanup.callback(link.close)
    if not link.wait_for_allocator(args.wait_allocator):
        raise UsageError(f"no allocator {where} after {args.wait_allocator:g} s (start one: {hint})")
    if not link.wait_until_free(args.wait_allocator):
        other = link.busy_with()
        raise UsageError(f"no status from the allocator {where} within {args.wait_allocator:g} s" if other is None else
                         f"allocator {where} is flying another run (run id {other}) and did not become free within "
                         f"{args.wait_allocator:g} s: one run owns a vehicle id at a time")
    mismatch = link.model_mismatch() if args.allocator == "zenoh" else None
    if mismatch is not None:
        groups = {s.group: s.omega_n_rad_s for s in vehicle.surfaces}
        raise UsageError(f"{mismatch} (start it with --actuators {vehicle.surfaces[0].zeta:g},{groups['wing']:g},"
                         f"{groups['tail']:g},{groups['body']:g})")
    return link


def format_link(link) -> str:
    """The transport's part of the summary: demand-to-command latency and what went wrong."""
    c = link.stats.counts()
    latency = "no answer" if c["answered"] == 0 else \
        f"p50 {c['latency_p50_ms']:.3f} ms, p99 {c['latency_p99_ms']:.3f} ms, max {c['latency_max_ms']:.3f} ms"
    return (f"link        {link.name} {link.clock}: demand->command {latency}; {c['late']} late, {c['lost']} lost, "
            f"{c['held_allocator_away']} held while the allocator was away; allocator fallbacks {c['fallbacks']}, "
            f"deadline misses {c['deadline_misses']}")


def _read(what: str, path, load):
    """``load()``, with a file that cannot be read or used turned into one UsageError line."""
    try:
        return load()
    except (VehicleFileError, ScenarioFileError) as err:
        raise UsageError(f"bad {what} file: {err}") from None
    except OSError as err:
        raise UsageError(f"cannot read {what} file {path}: {err.strerror or err}") from None
    except UnicodeDecodeError:
        raise UsageError(f"bad {what} file: {path}: not UTF-8 text") from None


def _flow_angles(choice: str | None) -> bool | None:
    """run_case's ``predict_flow_angles`` for a ``--flow-angles`` choice (None: the FDM's default)."""
    return None if choice is None else choice == "predict"


def _load(args) -> tuple:
    """(base vehicle, scenario) as the arguments name them, checked against each other and ``--duration``."""
    base = _read("vehicle", args.vehicle, lambda: load_base_vehicle(args.vehicle))
    if args.fdm == "jsbsim" and base.jsbsim is None:
        raise UsageError(f"--fdm jsbsim: vehicle {base.name} has no [jsbsim] section (e.g. schemas/vehicles/f22.toml)")
    if args.fdm == "jsbsim" and args.flow_angles == "predict":
        raise UsageError("--flow-angles predict: the jsbsim FDM has no small-angle flow model to propagate")
    if args.scenario_file is None and args.scenario is None:
        if args.fdm != "jsbsim":
            raise UsageError("one of the arguments --scenario --scenario-file is required")
        args.scenario = "T1-1"
    if args.scenario_file is not None:
        scenario = _read("scenario", args.scenario_file, lambda: load_scenario_file(args.scenario_file, base))
    else:
        try:
            scenario = get_scenario(args.scenario)
        except KeyError as err:
            raise UsageError(err.args[0]) from None
    for _, failure in scenario.failures:
        if not 0 <= failure.surface < base.m:
            raise UsageError(f"scenario {scenario.id} fails surface {failure.surface}, but vehicle {base.name} has "
                             f"only {base.m} surfaces")
    if args.duration is not None and not (math.isfinite(args.duration) and args.duration > 0):
        raise UsageError(f"--duration {args.duration:g}: must be a positive number of seconds")
    if args.duration is not None and args.duration < SAMPLE_PERIOD_S:
        raise UsageError(f"--duration {args.duration:g}: shorter than one {SAMPLE_PERIOD_S:g} s step")
    if args.json is not None and args.json.parent and not args.json.parent.exists():
        raise UsageError(f"--json {args.json}: directory {args.json.parent} does not exist")
    if args.solver != "osqp" and args.allocator != "mpca":
        raise UsageError("--solver applies to --allocator mpca (for the daemon: mpca-allocator --solver)")
    return base, scenario


def main(argv: list[str] | None = None) -> int:
    """Fly one case and print its summary (``mpca-sim``; ``--help`` lists the options). ``argv``: the command
    line without the program name (None: ``sys.argv[1:]``). Returns the exit code: 0 done (an unstable run
    included), 2 bad usage or an unusable file, allocator or viewer (one line on stderr), 130 interrupted."""
    try:
        args = build_parser().parse_args(argv)
    except SystemExit as exit_:  # --help (0) or an argparse usage error (2, already printed): return, not raise
        return exit_.code if isinstance(exit_.code, int) else (0 if exit_.code is None else 2)
    with contextlib.ExitStack() as cleanup:
        try:
            base, scenario = _load(args)
            try:
                for warning in realtime.apply(args):   # before any session or thread: they inherit it
                    print(f"{PROG}: warning: {warning}", file=sys.stderr)
            except ValueError as err:
                raise UsageError(str(err)) from None
            link = _connect(args, base, scenario, cleanup)
            telemetry = _open_telemetry(args, base, scenario, link)
        except UsageError as err:
            print(f"{PROG}: error: {err}", file=sys.stderr)
            return 2
        return _fly(args, base, scenario, link, telemetry)


def _fly(args, base, scenario, link, telemetry) -> int:
    """Run the case, print its summary, close the telemetry, write the JSON; the exit code."""
    bar = ProgressBar(sys.stderr) if (not args.no_progress and sys.stderr.isatty()) else None
    try:
        settings = MPCASettings(tracking_solver=args.solver) if args.allocator == "mpca" else None
        rep = run_case(scenario, args.allocator, args.duration, base, _flow_angles(args.flow_angles), progress=bar,
                       link=link, telemetry=telemetry, settings=settings, fdm=args.fdm)
    except BaseException as err:
        if telemetry is not None:   # what was logged stays readable (a file gets its footer)
            _close_telemetry(telemetry, None)
        if not isinstance(err, KeyboardInterrupt):
            raise
        print(f"{PROG}: interrupted", file=sys.stderr)
        return 130
    finally:
        if bar is not None:
            bar.close()
    print(format_summary(rep))
    telemetry_ok = telemetry is None or _close_telemetry(telemetry, rep.result)
    if link is not None:
        print(format_link(link))
    if args.json is not None:
        try:
            document = rep.to_json() | ({} if link is None else {"link": {"name": link.name, "clock": link.clock}
                                                                          | link.stats.counts()})
            args.json.write_text(json.dumps(document, indent=2, allow_nan=False) + "\n")
        except OSError as err:
            print(f"{PROG}: error: cannot write {args.json}: {err.strerror or err}", file=sys.stderr)
            return 2
        print(f"metrics     written to {args.json}")
    if not telemetry_ok:
        return 2
    if telemetry is not None and args.rerun.kind == "serve":
        return _keep_serving(telemetry)
    return 0


def _open_telemetry(args, base, scenario, link=None):
    """The run's Rerun sink for ``--rerun`` (None when off); a mode that cannot be used is a UsageError.
    Over a transport the recording id is the run's, so the daemon's ``--rerun`` joins the same recording."""
    if not args.rerun.enabled:
        return None
    from mpca.schemas.keys import recording_id
    from mpca.sim_client.loop import scenario_vehicle
    from mpca.sim_client.telemetry import Telemetry
    try:
        return Telemetry(args.rerun, scenario_vehicle(scenario, base), scenario_id=scenario.id,
                         allocator=args.allocator, recording_id=None if link is None else recording_id(link.run_id))
    except TelemetryError as err:
        raise UsageError(str(err)) from None


def _close_telemetry(telemetry, result) -> bool:
    """Flush and close the sink; print its line of the summary (or the error). True when all was sent."""
    try:
        telemetry.close(result)
    except TelemetryError as err:
        print(f"{PROG}: error: {err}", file=sys.stderr)
        return False
    if result is not None:
        print(f"rerun       {telemetry.summary()}")
    return True


def _keep_serving(telemetry) -> int:
    """``--rerun serve``: the server holds the recording for viewers that connect late; stop on Ctrl-C."""
    print(f"{PROG}: serving the recording until Ctrl-C", file=sys.stderr, flush=True)
    try:
        while True:   # bounded sleeps: Ctrl-C delivered to another thread is only acted on when this one runs
            time.sleep(0.2)
    except KeyboardInterrupt:
        pass
    finally:
        telemetry.shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main())
