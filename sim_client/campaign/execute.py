"""Execution on Ray: the thin shell that sends (case, allocator) jobs to Ray workers and hands back their rows.

A local Ray (``ray.init(address="local")``: always a new instance, never one another user started) has no
dashboard, usage statistics off and ``workers`` CPUs (default: all cores), and every address of it is 127.0.0.1.
Ray replaces a loopback node address by the machine's primary one unless ``RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER``
is 0 (its switch for single-machine platforms), so that is set for a local Ray, and for a cluster whose address
is on loopback (a driver on the head of a one-machine cluster). With an address (``ray://host:10001`` or
``host:6379``) the campaign joins that cluster instead, and ``workers`` caps the tasks in flight (default: the
cluster's CPUs). Every node must have this package installed, the same version (each row records the version its
worker ran).

One task flies one case with one allocator in-process (:func:`~.flight.result_row`, ``num_cpus=1``), the longest
first (:func:`longest_first`). The vehicle is put in the object store once. A case that raises comes back as a
failed row from the task itself; a task that dies (a worker crash, a lost node: Ray retries it once) becomes a
failed row here. The driver keeps a window of twice the concurrency in flight, so a stop loses little work.
Ctrl-C (or SIGTERM) returns at once; the caller has stored every row already handed back, and shutting Ray down
stops the tasks in flight.
"""
from __future__ import annotations

import logging
import os
import signal
import threading
from dataclasses import dataclass
from typing import Callable, Iterable

from mpca.schemas.vehicle import Vehicle

from .cases import Case
from .flight import failed_row, result_row

__all__ = ["Job", "start_ray", "stop_ray", "run_jobs", "is_loopback", "LOCALHOST"]

LOCALHOST = "127.0.0.1"
SINGLE_MACHINE = "RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER"   # 0: Ray keeps a loopback node address (module docstring)
WAIT_S = 0.5              # ray.wait timeout: how long a Ctrl-C may wait to be seen
WINDOW_PER_WORKER = 2     # tasks in flight per worker: one running, one ready to start
RELATIVE_COST = {"mpca": 1.8}   # worker time per simulated second against the static allocators' 1 (the 1000-case
# campaign: MPCA 9.8 s per 50 s run, MOIC 5.4 s)


def longest_first(jobs: Iterable[Job]) -> list[Job]:
    """The jobs by expected cost, longest first (otherwise in their order): the last to finish is then a short one,
    so the workers run out of work together instead of one waiting for another's long last run."""
    return sorted(jobs, key=lambda job: -job.case.duration_s * RELATIVE_COST.get(job.allocator, 1.0))


@dataclass(frozen=True)
class Job:
    """One run: a case flown by one allocator."""

    case: Case
    allocator: str

    @property
    def key(self) -> tuple[str, str]:
        return self.case.case_id, self.allocator


def _ray(loopback: bool | None = None):
    """Ray, with usage statistics off and, when ``loopback`` is given, this node's addresses on 127.0.0.1 or not."""
    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")   # read when Ray starts: no usage reports
    if loopback is not None:
        os.environ[SINGLE_MACHINE] = "0" if loopback else "1"
    import ray
    if loopback is not None:
        from ray._private import ray_constants   # Ray reads the switch once, on import: mirror it if imported already
        ray_constants.ENABLE_RAY_CLUSTER = not loopback
    return ray


def is_loopback(address: str) -> bool:
    """Whether a Ray address (``host:port`` or ``ray://host:port``) names this machine's loopback interface."""
    host = address.split("://", 1)[-1].rsplit(":", 1)[0].strip("[]")
    return host == "localhost" or host == "::1" or host.startswith("127.")


def start_ray(address: str | None = None, workers: int | None = None) -> int:
    """Start a local Ray (``address`` None) or join a cluster; return how many tasks to keep running at once."""
    ray = _ray(loopback=address is None or is_loopback(address))
    common = {"include_dashboard": False, "log_to_driver": False, "logging_level": logging.WARNING}
    if address is None:
        cpus = workers or os.cpu_count() or 1
        ray.init(address="local", num_cpus=cpus, _node_ip_address=LOCALHOST, **common)
        return cpus
    own = {"_node_ip_address": LOCALHOST} if is_loopback(address) and "://" not in address else {}
    ray.init(address=address, **own, **common)
    total = max(1, int(ray.cluster_resources().get("CPU", 1)))
    return min(workers, total) if workers else total


def stop_ray() -> None:
    ray = _ray()
    if ray.is_initialized():
        ray.shutdown()


class _Interrupt:
    """A signal handler for SIGINT and SIGTERM that notes the stop and raises KeyboardInterrupt: the loop also checks
    the note, so a stop is not lost where a library catches the exception (and a later step carries on)."""

    def __init__(self):
        self.requested = False

    def __call__(self, signum, frame):
        self.requested = True
        raise KeyboardInterrupt


def run_jobs(jobs: Iterable[Job], vehicle: Vehicle, campaign: str, on_row: Callable[[dict], None],
             concurrency: int) -> bool:
    """Fly ``jobs`` on the Ray this process has started or joined; call ``on_row`` with each row as it arrives.

    Returns True when every job has run, False when stopped by Ctrl-C or SIGTERM (the tasks in flight are left to
    the shutdown of Ray).
    """
    ray = _ray()
    remote = ray.remote(num_cpus=1, max_retries=1)(result_row)
    vehicle_ref = ray.put(vehicle)
    queue, pending = iter(longest_first(jobs)), {}
    main = threading.current_thread() is threading.main_thread()   # signal handlers live in the main thread
    interrupt = _Interrupt()
    previous = {s: signal.signal(s, interrupt) for s in (signal.SIGINT, signal.SIGTERM)} if main else {}
    try:
        while not interrupt.requested:
            while len(pending) < WINDOW_PER_WORKER * concurrency and (job := next(queue, None)) is not None:
                pending[remote.remote(job.case, job.allocator, vehicle_ref, campaign)] = job
            if not pending:
                return True
            ready, _ = ray.wait(list(pending), num_returns=1, timeout=WAIT_S)
            for ref in ready:
                job = pending.pop(ref)
                try:
                    row = ray.get(ref)
                except Exception as err:  # noqa: BLE001  (the task died: a result of the campaign)
                    row = failed_row(job.case, job.allocator, campaign, vehicle.m, f"{type(err).__name__}: {err}")
                on_row(row)
        return False
    except KeyboardInterrupt:
        # No ray.cancel: force-cancelling a task whose reply is on its way crashed the driver in Ray 2.61 ("Tried
        # to complete task that was not pending"). The caller shuts Ray down, which stops what is in flight.
        return False
    finally:
        for signum, handler in previous.items():
            signal.signal(signum, handler)
