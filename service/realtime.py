"""Deployment options of a real-time process, shared by ``mpca-allocator`` and ``mpca-sim`` (``docs/design.md`` §6).

All off by default; each applies to the whole process (every thread it has, and every thread it starts later,
which inherits them), so the CLIs apply them before they open a Zenoh session or start a thread:

- ``--rt-priority N``: SCHED_FIFO at priority N (1..99). Where the process may not (no CAP_SYS_NICE, no RT
  budget), a warning says so and the process runs on at its normal priority.
- ``--cpu LIST``: CPU affinity, e.g. ``1`` or ``0,1`` or ``0-3``.
- ``--lock-memory``: ``mlockall(MCL_CURRENT | MCL_FUTURE)``, so no page of the process is ever swapped out or
  faulted in on the step path.

The interpreter's thread switch interval is always shortened (``SWITCH_INTERVAL_S``): a thread that has data to
hand on (a Zenoh callback with a command) then waits at most that long for the interpreter lock held by a
computing thread, instead of Python's default 5 ms.
"""
from __future__ import annotations

import argparse
import ctypes
import logging
import os
import sys

log = logging.getLogger("mpca.realtime")

SWITCH_INTERVAL_S = 0.0002   # 0.2 ms, against Python's 5 ms
_MCL_CURRENT, _MCL_FUTURE = 1, 2


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The three options, as both CLIs offer them."""
    group = parser.add_argument_group("real-time deployment (all off by default)")
    group.add_argument("--rt-priority", type=int, metavar="N", default=None,
                       help="run every thread under SCHED_FIFO at priority N (1..99); a warning if not permitted")
    group.add_argument("--cpu", metavar="LIST", default=None,
                       help="pin the process to these CPUs, e.g. 1 or 0,1 or 0-3")
    group.add_argument("--lock-memory", action="store_true",
                       help="lock all present and future memory (mlockall): no page faults on the step path")


def parse_cpus(text: str) -> set[int]:
    """``"1"``, ``"0,1"``, ``"0-3"`` to a set of CPU numbers; ValueError for anything else or an empty set."""
    cpus: set[int] = set()
    for part in text.split(","):
        first, _, last = part.strip().partition("-")
        if not first.isdigit() or (last and not last.isdigit()):
            raise ValueError(f"--cpu {text!r}: expected CPU numbers like 1, 0,1 or 0-3")
        cpus.update(range(int(first), int(last or first) + 1))
    if not cpus:
        raise ValueError(f"--cpu {text!r}: no CPU")
    return cpus


def _threads() -> list[int]:
    try:
        return [int(tid) for tid in os.listdir("/proc/self/task")]
    except OSError:
        return [0]


def apply(args) -> list[str]:
    """Apply what ``args`` asks for; the warnings (also logged) for what could not be done. ValueError for a bad
    ``--rt-priority`` or ``--cpu`` value."""
    sys.setswitchinterval(SWITCH_INTERVAL_S)
    warnings = []
    if args.cpu is not None:
        cpus = parse_cpus(args.cpu)
        try:
            for tid in _threads():
                os.sched_setaffinity(tid, cpus)
        except OSError as err:
            warnings.append(f"--cpu {args.cpu}: not applied ({err.strerror or err})")
    if args.rt_priority is not None:
        if not 1 <= args.rt_priority <= 99:
            raise ValueError(f"--rt-priority {args.rt_priority}: expected 1..99")
        try:
            for tid in _threads():
                os.sched_setscheduler(tid, os.SCHED_FIFO, os.sched_param(args.rt_priority))
        except (OSError, AttributeError) as err:
            warnings.append(f"--rt-priority {args.rt_priority}: SCHED_FIFO not permitted here "
                            f"({getattr(err, 'strerror', None) or err}); running at normal priority")
    if args.lock_memory:
        libc = ctypes.CDLL(None, use_errno=True)
        if libc.mlockall(_MCL_CURRENT | _MCL_FUTURE) != 0:
            warnings.append(f"--lock-memory: mlockall failed ({os.strerror(ctypes.get_errno())}); memory not locked")
    for warning in warnings:
        log.warning("%s", warning)
    return warnings


def normal_priority() -> None:
    """Every thread back to the normal time-sharing policy (a benchmark that measured several configurations)."""
    for tid in _threads():
        try:
            os.sched_setscheduler(tid, os.SCHED_OTHER, os.sched_param(0))
        except OSError:
            pass
