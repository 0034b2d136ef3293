"""``mpca-allocator``: the allocator daemon for one vehicle over Zenoh (docs/design.md §5-§8)."""
from __future__ import annotations

import argparse
import contextlib
import logging
import signal
import sys
import threading
import time
from dataclasses import replace

from mpca.schemas.contract import SAMPLE_PERIOD_S
from mpca.schemas.vehicle import DEFAULT_VEHICLE, VehicleFileError, load_vehicle

from . import realtime
from .allocation.settings import MPCASettings, TrackingSolver
from .allocator import METHOD_LABELS
from .daemon import AllocatorDaemon, config_document
from .mavlink_endpoint import MavlinkEndpoint, load_key
from .monitor import FallbackChain, StepMonitor
from .rehearsal import REHEARSAL_LEAD_S
from .zenoh_session import DEFAULT_ENDPOINT, MODES, open_session
from .zenoh_transport import ZenohTransport

SIGNAL_POLL_S = 0.2   # how often the main thread looks at the stop flag (and so runs a pending signal's handler)


class SlowedAllocator:
    """The primary allocator made slow on purpose (``--inject-delay-ms``), to exercise the fallbacks."""

    def __init__(self, inner, delay_s: float):
        self.inner, self.delay_s = inner, delay_s

    def step(self, demand):
        time.sleep(self.delay_s)
        return self.inner.step(demand)

    def __getattr__(self, name):
        return getattr(self.inner, name)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="mpca-allocator",
        description="Allocator daemon: subscribes to mpca/<id>/demand and mpca/<id>/failure over Zenoh, "
                    "answers each demand on mpca/<id>/surfaces within the step budget (MPCA, falling back "
                    "to MOIC, then to holding the last command), publishes mpca/<id>/status at 5 Hz.")
    p.add_argument("--vehicle", default=str(DEFAULT_VEHICLE), help="vehicle file (default: %(default)s)")
    p.add_argument("--id", default="x40a", help="vehicle id in the key expressions (default: %(default)s)")
    p.add_argument("--listen", action="append", default=None, metavar="ENDPOINT",
                   help=f"Zenoh endpoint to listen on, repeatable (default: {DEFAULT_ENDPOINT} in peer and "
                        "router mode, none in client mode)")
    p.add_argument("--connect", action="append", default=[], metavar="ENDPOINT",
                   help="Zenoh endpoint to connect to, e.g. a router's tcp/127.0.0.1:7447 (repeatable)")
    p.add_argument("--mode", choices=MODES, default="peer", help="Zenoh mode (default: %(default)s)")
    p.add_argument("--zenoh-config", metavar="FILE", default=None,
                   help="a Zenoh configuration file (JSON5: authentication, TLS, access control, ...) under the "
                        "command line's mode and endpoints; scouting stays off (precedence: "
                        "service/zenoh_session.py)")
    p.add_argument("--connect-timeout", type=float, default=10.0, metavar="SECONDS",
                   help="client mode: keep trying to reach the router this long (default: %(default)s)")
    p.add_argument("--method", choices=METHOD_LABELS, default="mpca",
                   help="primary allocator; MOIC answers when it fails or overruns half the budget (none when the "
                        "primary is moic), then the last command is held (default: %(default)s)")
    p.add_argument("--solver", choices=[s.value for s in TrackingSolver], default="osqp",
                   help="back end of MPCA's tracking QP: osqp (ADMM) or lcp (Lemke's method on the LCP of paper "
                        "eq. 21-22); the target QP always runs on OSQP (default: %(default)s)")
    p.add_argument("--budget-ms", type=float, default=20.0,
                   help="step budget from a demand's arrival to its command, ms (default: %(default)s)")
    p.add_argument("--rehearse-ms", type=float, default=REHEARSAL_LEAD_S * 1e3, metavar="MS",
                   help="rehearse each real-time step on a shadow chain this long before the next demand is due, "
                        "so that it finds its code and data in the caches (one more step of CPU per period; "
                        "never in lockstep or while the CPUs are busy); 0: off (default: %(default)s)")
    p.add_argument("--actuators", metavar="ZETA,W,T,B", default=None,
                   help="override the vehicle file's actuators: damping ζ for all, natural frequencies in rad/s "
                        "for wing, tail and body surfaces (the paper's tables), e.g. 0.7,12,8,5")
    p.add_argument("--mavlink", metavar="udpin:HOST:PORT", default=None,
                   help="also serve MAVLink 2 on UDP, e.g. udpin:127.0.0.1:14560 (default: off)")
    p.add_argument("--mavlink-key", metavar="FILE", default=None,
                   help="MAVLink 2 signing key (64 hex digits, or a passphrase): failure commands must be signed")
    p.add_argument("--mavlink-tlog", metavar="FILE", default=None,
                   help="write every MAVLink frame in and out to FILE, a tlog (read it with tools/mavlogdump.py)")
    p.add_argument("--no-zenoh", action="store_true", help="serve MAVLink only (needs --mavlink)")
    p.add_argument("--rerun", metavar="MODE", default="off",
                   help="log the allocator's side (target y^r vs the preview, iterations, compute time, method) to "
                        "Rerun: connect[=URL] (a viewer; the simulator's --rerun connect joins the same recording) "
                        "or save=FILE.rrd; off (default)")
    p.add_argument("--inject-delay-ms", type=float, default=0.0,
                   help="testing: make the primary this many ms slower per step (default: 0)")
    p.add_argument("--log-level", default="INFO", choices=("DEBUG", "INFO", "WARNING", "ERROR"))
    realtime.add_arguments(p)
    return p


class UsageError(Exception):
    """A setting, file, port or endpoint that cannot be used: one line on stderr, exit code 2."""


def _vehicle(args):
    """The vehicle file, with ``--actuators`` applied."""
    try:
        vehicle = load_vehicle(args.vehicle)
    except VehicleFileError as err:
        raise UsageError(str(err)) from None
    if args.actuators is None:
        return vehicle
    try:
        zeta, wing, tail, body = (float(x) for x in args.actuators.split(","))
        if min(zeta, wing, tail, body) <= 0:
            raise ValueError
    except ValueError:
        raise UsageError(f"--actuators {args.actuators!r}: expected four positive numbers ZETA,W,T,B") from None
    return vehicle.with_actuators(zeta, {"wing": wing, "tail": tail, "body": body})


def _chain(args, vehicle) -> FallbackChain:
    """``--method`` (and ``--solver``) with MOIC behind it; ``--inject-delay-ms`` slows the first stage."""
    settings = MPCASettings(tracking_solver=args.solver) if args.method == "mpca" else None
    chain = FallbackChain.default(vehicle, args.method, settings)
    if args.inject_delay_ms <= 0:
        return chain
    first, *rest = chain.stages
    return FallbackChain((replace(first, method=SlowedAllocator(first.method, args.inject_delay_ms / 1e3)), *rest))


def _transports(args, vehicle, chain, cleanup: contextlib.ExitStack) -> list:
    """The MAVLink endpoint (``--mavlink``) and the Zenoh transport (unless ``--no-zenoh``), Zenoh first."""
    if args.no_zenoh and args.mavlink is None:
        raise UsageError("--no-zenoh leaves nothing to serve: give --mavlink udpin:HOST:PORT")
    if args.mavlink_tlog is not None and args.mavlink is None:
        raise UsageError("--mavlink-tlog records the MAVLink endpoint: give --mavlink udpin:HOST:PORT")
    transports = []
    if args.mavlink is not None:
        try:
            key = None if args.mavlink_key is None else load_key(args.mavlink_key)
            transports.append(MavlinkEndpoint(args.mavlink, vehicle, key, tlog=args.mavlink_tlog))
        except (ValueError, OSError) as err:
            raise UsageError(str(err)) from None
    if not args.no_zenoh:
        listen = args.listen if args.listen is not None else ([] if args.mode == "client" else [DEFAULT_ENDPOINT])
        try:
            session = open_session(args.mode, listen=listen, connect=args.connect,
                                   retry_s=args.connect_timeout if args.mode == "client" else 0.0,
                                   config_file=args.zenoh_config)
        except ValueError as err:   # the config file
            raise UsageError(str(err)) from None
        except Exception as err:   # zenoh raises its own error type for a busy port or a bad endpoint
            raise UsageError(f"cannot open the Zenoh session ({args.mode}, listen {listen}, "
                             f"connect {args.connect}): {err}") from None
        cleanup.callback(session.close)
        config = config_document(vehicle, args.id, args.method, args.budget_ms / 1e3, chain.primary.settings)
        transports.insert(0, ZenohTransport(session, args.id, config))
    return transports


def _daemon(args, cleanup: contextlib.ExitStack) -> tuple[AllocatorDaemon, list]:
    if not args.budget_ms > 0:
        raise UsageError(f"--budget-ms {args.budget_ms}: must be > 0")
    if not 0 <= args.rehearse_ms < 1e3 * SAMPLE_PERIOD_S:
        raise UsageError(f"--rehearse-ms {args.rehearse_ms}: expected 0 (off) up to the period, "
                         f"{1e3 * SAMPLE_PERIOD_S:g} ms")
    vehicle = _vehicle(args)
    monitor = StepMonitor(vehicle, lambda: _chain(args, vehicle), budget_s=args.budget_ms / 1e3)
    transports = _transports(args, vehicle, monitor.chain, cleanup)
    telemetry = None
    if args.rerun != "off":
        try:
            from .telemetry import DaemonTelemetry
            telemetry = DaemonTelemetry(args.rerun)
        except ValueError as err:
            raise UsageError(str(err)) from None
    return AllocatorDaemon(monitor, telemetry=telemetry,
                           rehearsal_lead_s=args.rehearse_ms / 1e3 if args.rehearse_ms else None), transports


def main(argv=None) -> int:
    """Run the allocator daemon until SIGINT or SIGTERM (``mpca-allocator``; ``--help`` lists the options).
    ``argv``: the command line without the program name (None: ``sys.argv[1:]``). Returns the exit code: 0 after
    a clean stop, 2 for a setting, file, port or endpoint that cannot be used (one line on stderr)."""
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=args.log_level, format="%(asctime)s %(name)s %(levelname)s %(message)s")
    with contextlib.ExitStack() as cleanup:
        try:
            try:
                realtime.apply(args)   # before any session or thread: they inherit it
            except ValueError as err:
                raise UsageError(str(err)) from None
            daemon, transports = _daemon(args, cleanup)
            stop = threading.Event()
            for sig in (signal.SIGINT, signal.SIGTERM):
                signal.signal(sig, lambda *_: stop.set())
            try:
                daemon.start(transports)
            except OSError as err:   # the UDP port is taken, say
                raise UsageError(f"cannot start: {err}") from None
        except UsageError as err:
            print(f"mpca-allocator: {err}", file=sys.stderr)
            return 2
        # a bounded wait, again and again: a signal delivered to one of Zenoh's threads only flags itself to the
        # interpreter, which runs the handler when this thread next runs (an unbounded wait once missed SIGTERM)
        while not stop.wait(SIGNAL_POLL_S):
            pass
        daemon.stop()
    return 0


if __name__ == "__main__":
    sys.exit(main())
