"""Deployment options of a real-time process, shared by ``mpca-allocator`` and ``mpca-sim`` (``docs/design.md`` §6).

Each applies to the whole process (every thread it has, and every thread it starts later, which inherits them), so
the CLIs apply them before they open a Zenoh session or start a thread:

- ``--sched-slice-us US`` (on by default, 100 µs; 0 asks for nothing, the kernel's default slice stays): the time
  slice the process asks of the kernel's fair scheduler (EEVDF, Linux 6.12 and later; ``sched_setattr``,
  unprivileged). A task that asks for a shorter slice gets an earlier virtual deadline, so it is picked sooner
  when it wakes among busy ones: the step path's wake-ups wait less behind CPU-bound processes, at no cost to a
  process that mostly sleeps. An older kernel ignores the request.

Off by default:

- ``--rt-priority N``: SCHED_FIFO at priority N (1..99). Where the process may not (no CAP_SYS_NICE, no RT
  budget), a warning says so and the process runs on at its normal priority.
- ``--cpu LIST``: CPU affinity, e.g. ``1`` or ``0,1`` or ``0-3``.
- ``--lock-memory``: ``mlockall(MCL_CURRENT | MCL_FUTURE)``, so no page of the process is ever swapped out or
  faulted in on the step path.
- ``--cpu-latency-us US``: the CPUs kept within US µs of waking while the process runs (the kernel's CPU latency
  request, ``/dev/cpu_dma_latency``, held open: idle states slower to leave are not entered; 0: an idle CPU
  polls instead of halting). Machine-wide and costly in power (on a virtual machine the host sees the CPUs busy);
  nothing runnable waits for it, the idle loop gives way at once. Where the device may not be written (root only
  by default), a warning says so.

The interpreter's thread switch interval is always shortened (``SWITCH_INTERVAL_S``): a thread that has data to
hand on (a Zenoh callback with a command) then waits at most that long for the interpreter lock held by a
computing thread, instead of Python's default 5 ms.
"""
from __future__ import annotations

import argparse
import ctypes
import logging
import os
import platform
import struct
import sys

log = logging.getLogger("mpca.realtime")

SWITCH_INTERVAL_S = 0.0002   # 0.2 ms, against Python's 5 ms
SCHED_SLICE_US = 100          # the shortest slice the kernel accepts (100 µs .. 100 ms)
_MCL_CURRENT, _MCL_FUTURE = 1, 2
_SCHED_SETATTR = {"x86_64": 314, "aarch64": 274}   # syscall numbers
CPU_LATENCY_DEVICE = "/dev/cpu_dma_latency"
CPU_LATENCY_MAX_US = 1_000_000
_cpu_latency_request = None   # the device, open: the kernel keeps the request until it is closed


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The five options, as both CLIs offer them."""
    group = parser.add_argument_group("real-time deployment")
    group.add_argument("--sched-slice-us", type=int, metavar="US", default=SCHED_SLICE_US,
                       help="time slice asked of the fair scheduler, 100..100000 us, so that a waking thread is "
                            "picked sooner among busy ones (Linux 6.12+, unprivileged); 0: no request, the kernel's "
                            "default stays (default: %(default)s)")
    group.add_argument("--rt-priority", type=int, metavar="N", default=None,
                       help="run every thread under SCHED_FIFO at priority N (1..99); a warning if not permitted "
                            "(default: off)")
    group.add_argument("--cpu", metavar="LIST", default=None,
                       help="pin the process to these CPUs, e.g. 1 or 0,1 or 0-3 (default: off)")
    group.add_argument("--lock-memory", action="store_true",
                       help="lock all present and future memory (mlockall): no page faults on the step path "
                            "(default: off)")
    group.add_argument("--cpu-latency-us", type=int, metavar="US", default=None,
                       help="keep every CPU within US microseconds of waking while running (/dev/cpu_dma_latency, "
                            "machine-wide: deeper idle states are not entered; 0: idle CPUs poll, which costs power); "
                            "a warning if not permitted (default: off)")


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


def request_slice(slice_us: int) -> str | None:
    """Ask the fair scheduler for a ``slice_us`` time slice for every thread (``sched_setattr``, SCHED_OTHER with
    ``sched_runtime``; each thread's nice value kept); threads started later inherit it. A warning where the
    kernel refuses, else None. ValueError outside 100..100 000 µs."""
    if not 100 <= slice_us <= 100_000:
        raise ValueError(f"--sched-slice-us {slice_us}: expected 100..100000 (or 0: no request)")
    number = _SCHED_SETATTR.get(platform.machine())
    if number is None:
        return f"--sched-slice-us {slice_us}: not supported on {platform.machine()}; the kernel's slice kept"
    libc = ctypes.CDLL(None, use_errno=True)

    def ask(tid: int) -> None:
        nice = os.getpriority(os.PRIO_PROCESS, tid)
        # struct sched_attr (version 0, 48 bytes): size, policy, flags, nice, priority, runtime, deadline, period
        attr = ctypes.create_string_buffer(struct.pack("IIQiIQQQ", 48, os.SCHED_OTHER, 0, nice, 0, slice_us * 1000,
                                                       0, 0))
        if libc.syscall(number, tid, attr, 0) != 0:
            errno = ctypes.get_errno()
            raise OSError(errno, os.strerror(errno))

    try:
        _each_thread(ask)
    except OSError as err:
        return f"--sched-slice-us {slice_us}: not applied ({err.strerror})"
    return None


def hold_cpu_latency(latency_us: int) -> str | None:
    """Ask the kernel to keep every CPU within ``latency_us`` µs of waking, until the process ends (its CPU latency
    request: ``/dev/cpu_dma_latency`` written and held open). A second call replaces the first. A warning where the
    device may not be written, else None. ValueError outside 0..``CPU_LATENCY_MAX_US``."""
    global _cpu_latency_request
    if not 0 <= latency_us <= CPU_LATENCY_MAX_US:
        raise ValueError(f"--cpu-latency-us {latency_us}: expected 0..{CPU_LATENCY_MAX_US}")
    try:
        device = open(CPU_LATENCY_DEVICE, "wb", buffering=0)
        try:
            device.write(struct.pack("i", latency_us))
        except OSError:
            device.close()
            raise
    except OSError as err:
        return f"--cpu-latency-us {latency_us}: not applied ({err.strerror or err}); the CPUs' idle states unchanged"
    previous, _cpu_latency_request = _cpu_latency_request, device
    if previous is not None:
        previous.close()
    return None


def _each_thread(action) -> None:
    """``action(tid)`` for every thread of this process; one that has ended meanwhile is skipped (ESRCH)."""
    for tid in _threads():
        try:
            action(tid)
        except ProcessLookupError:
            continue


def apply(args) -> list[str]:
    """Apply what ``args`` asks for; the warnings (also logged) for what could not be done. ValueError for a bad
    ``--sched-slice-us``, ``--rt-priority``, ``--cpu`` or ``--cpu-latency-us`` value."""
    sys.setswitchinterval(SWITCH_INTERVAL_S)
    warnings = []
    if args.sched_slice_us:   # before SCHED_FIFO: it sets the policy back to SCHED_OTHER
        warning = request_slice(args.sched_slice_us)
        if warning is not None:
            warnings.append(warning)
    if args.cpu is not None:
        cpus = parse_cpus(args.cpu)
        try:
            _each_thread(lambda tid: os.sched_setaffinity(tid, cpus))
        except OSError as err:
            warnings.append(f"--cpu {args.cpu}: not applied ({err.strerror or err})")
    if args.rt_priority is not None:
        if not 1 <= args.rt_priority <= 99:
            raise ValueError(f"--rt-priority {args.rt_priority}: expected 1..99")
        try:
            _each_thread(lambda tid: os.sched_setscheduler(tid, os.SCHED_FIFO, os.sched_param(args.rt_priority)))
        except (OSError, AttributeError) as err:
            warnings.append(f"--rt-priority {args.rt_priority}: SCHED_FIFO not permitted here "
                            f"({getattr(err, 'strerror', None) or err}); running at normal priority")
    if args.lock_memory:
        libc = ctypes.CDLL(None, use_errno=True)
        if libc.mlockall(_MCL_CURRENT | _MCL_FUTURE) != 0:
            warnings.append(f"--lock-memory: mlockall failed ({os.strerror(ctypes.get_errno())}); memory not locked")
    if args.cpu_latency_us is not None:
        warning = hold_cpu_latency(args.cpu_latency_us)
        if warning is not None:
            warnings.append(warning)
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
