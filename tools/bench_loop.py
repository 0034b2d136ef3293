#!/usr/bin/env python3
"""Demand→command latency over Zenoh on loopback, lockstep and real time, where the time goes, under load.

Starts ``mpca-allocator`` (a real process, peer to peer on 127.0.0.1) and flies a paper scenario through it
twice: lockstep (the simulator waits for every command) and real time (50 Hz wall clock). The latency is
taken in the simulator from putting the demand bundle to receiving its decoded command (both clocks in the
simulator's process). After each flight the allocator's ``mpca/<id>/timing`` query gives its side of the step
(decode, allocate, encode, publish); the simulator's own stages are the demand's encoding and the wake-up of its
loop after the command arrived.

``--load K`` starts K CPU-burning processes of its own for the measurement (they stop by themselves after the
bench's time, and the bench stops them by pid). Each burner runs in a session of its own, as other programs on a
machine do (a service, another terminal's command), while the allocator runs in the bench's session beside this
simulator: where the kernel schedules each session's processes as a group (autogroup, on by default in most
distributions), the loop under test then competes with the load as one group, instead of thread by thread among the
burners (``--one-session``: the burners in the bench's session too, as before). ``--rt-priority N`` runs the
allocator and this simulator under SCHED_FIFO N (``--cpu``, ``--lock-memory``, ``--cpu-latency-us`` likewise;
``--allocator-cpu`` gives the allocator CPUs of its own). ``--matrix`` runs the three configurations of the README
in turn (idle; 2 burners; 4 burners with priority 50). In the same process, the in-process wire link (codec +
deadline monitor, no transport) and the allocator alone (``Allocator``, MPCA) give the step without Zenoh: both
step on each demand of one lockstep flight, back to back in alternating order, and the wire's overhead is the p50
of the per-step differences (the machine's speed drifts between two separate runs).

Prints p50/p99/p99.9/max; ``--json FILE`` writes ``{"options": {...}, "configurations": [{"load", "rt_priority",
"lockstep": {...}, "realtime": {...}}], "inprocess_wire_step": {...}, "allocator_step": {...},
"wire_overhead_p50_ms"}``; each flight's entry holds its percentiles, its counts (late and at which steps, lost,
deadline misses, fallbacks), its slowest steps ([sequence, ms]), the allocator's stage percentiles and its own
slowest steps (each with its stages, the time its thread was on a CPU, its wait for the step lock and who held
it), the rehearsals, the host's steal share, the share of the CPUs' time the machine's other processes took, and
with ``--probe-host`` the probe's CPUs and how many slow steps were at least half in one of its stalls (and each
configuration's ``host_speed``, measured before it starts: ``tools/host_speed.py``). Each
configuration's ``realtime_over_lockstep_cost`` is the allocator's step in the real-time flight over the lockstep one
(its stages' p50s added): the same code, slower where the machine runs a thread that sleeps slower
(``tools/host_speed.py``).
"""
from __future__ import annotations

import argparse
import json
import os
import socket
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "tools"))

import mpca.schemas  # noqa: E402,F401  (first: one BLAS thread, before numpy loads)
import host_probe  # noqa: E402
import host_speed  # noqa: E402
import numpy as np  # noqa: E402
from mpca.schemas import keys  # noqa: E402
from mpca.service import realtime  # noqa: E402
from mpca.service.allocator import Allocator  # noqa: E402
from mpca.service.rehearsal import PROC_STAT, REHEARSAL_LEAD_S, cpu_fields  # noqa: E402
from mpca.service.zenoh_session import open_session  # noqa: E402
from mpca.sim_client.loop import run, scenario_vehicle  # noqa: E402
from mpca.sim_client.scenarios import get_scenario  # noqa: E402
from mpca.sim_client.wire_link import WireLink  # noqa: E402
from mpca.sim_client.zenoh_link import ZenohLink  # noqa: E402

MATRIX = ((0, None), (2, None), (4, 50))   # (burners, SCHED_FIFO priority): the README's three configurations
# the options the processes ran with (and where the burners ran: sessions), as the report records them
OPTIONS = ("sched_slice_us", "rehearse_ms", "cpu", "allocator_cpu", "lock_memory", "cpu_latency_us",
           "one_session", "probe_host")
BURN = "import sys, time\nend = time.monotonic() + float(sys.argv[1])\nwhile time.monotonic() < end:\n    pass\n"
SLOWEST_KEPT = 5   # the slowest steps of each flight in the JSON, [sequence, ms]: where the maximum comes from
SLOW_STEP_S = (2e-3, 5e-3)   # --probe-host: the steps this slow, and how many of them were half in a host stall


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def cpu_jiffies() -> list[int]:
    """All CPUs' time so far by kind (:func:`~mpca.service.rehearsal.cpu_fields`, 1/100 s)."""
    with open(PROC_STAT) as stat:
        return cpu_fields(stat.read())


def steal_share(before: list[int], after: list[int]) -> float:
    """The share of the CPUs' time the host took (steal) between two :func:`cpu_jiffies` samples."""
    spent = [b - a for a, b in zip(before, after)]
    return spent[7] / sum(spent) if sum(spent) > 0 else 0.0


def process_jiffies(pids) -> int:
    """User and system time so far of these processes, every thread of each (/proc/<pid>/stat, 1/100 s); one that
    has ended counts 0."""
    total = 0
    for pid in pids:
        try:
            with open(f"/proc/{pid}/stat") as stat:
                fields = stat.read().rsplit(")", 1)[1].split()   # after the name: field 3 (state) on
            total += int(fields[11]) + int(fields[12])            # utime, stime: fields 14 and 15
        except (OSError, IndexError, ValueError):
            continue
    return total


def other_share(before: list[int], after: list[int], ours: int) -> float:
    """The share of the CPUs' time that went to processes not in the bench (user, nice and system time less
    ``ours``, the bench's processes' own jiffies between the two :func:`cpu_jiffies` samples)."""
    spent = [b - a for a, b in zip(before, after)]
    return max(0, sum(spent[:3]) - ours) / sum(spent) if sum(spent) > 0 else 0.0


def percentiles(seconds) -> dict:
    ms = np.asarray(seconds) * 1e3
    if ms.size == 0:
        return {"steps": 0}
    return {"p50_ms": float(np.percentile(ms, 50)), "p99_ms": float(np.percentile(ms, 99)),
            "p999_ms": float(np.percentile(ms, 99.9)), "max_ms": float(ms.max()), "steps": int(ms.size)}


class PairedLinks:
    """The in-process wire link and the allocator alone stepped on the same demand, back to back in alternating
    order, each timed (the machine's speed drifts by tens of percent between two separate runs, so the wire's own
    cost is the per-step difference); the loop flies on the wire link's command."""

    def __init__(self, wire, alone):
        self.wire, self.alone = wire, alone
        self.wire_s, self.alone_s = [], []

    @staticmethod
    def _timed(link, demand):
        start = time.perf_counter()
        result = link.step(demand)
        return time.perf_counter() - start, result

    def step(self, demand):
        if len(self.wire_s) % 2:
            wire_s, result = self._timed(self.wire, demand)
            alone_s = self._timed(self.alone, demand)[0]
        else:
            alone_s = self._timed(self.alone, demand)[0]
            wire_s, result = self._timed(self.wire, demand)
        self.wire_s.append(wire_s)
        self.alone_s.append(alone_s)
        return result

    def set_failure(self, failure):
        self.wire.set_failure(failure)
        self.alone.set_failure(failure)


def start_burners(count: int, seconds: float, own_sessions: bool = True) -> list[subprocess.Popen]:
    """``count`` CPU-burning processes that stop by themselves after ``seconds``; each in a session of its own
    (``setsid``: a group of its own where the kernel schedules sessions as groups), or in this one."""
    return [subprocess.Popen([sys.executable, "-c", BURN, str(seconds)], start_new_session=own_sessions)
            for _ in range(count)]


def allocator_command(endpoint: str, actuators: str, rt_priority, args) -> list[str]:
    command = [sys.executable, "-m", "mpca.service.cli", "--listen", endpoint, "--id", "bench", "--actuators",
               actuators, "--log-level", "WARNING"]
    command += ["--sched-slice-us", str(args.sched_slice_us), "--rehearse-ms", str(args.rehearse_ms)]
    if rt_priority is not None:
        command += ["--rt-priority", str(rt_priority)]
    cpu = args.cpu if args.allocator_cpu is None else args.allocator_cpu
    if cpu is not None:
        command += ["--cpu", cpu]
    if args.zenoh_config is not None:
        command += ["--zenoh-config", str(args.zenoh_config)]
    if args.cpu_latency_us is not None:
        command += ["--cpu-latency-us", str(args.cpu_latency_us)]
    return command + (["--lock-memory"] if args.lock_memory else [])


def host_stalls(probes: list[dict], s) -> dict:
    """The host probe's CPUs and the flight's slow steps: how many of those a stall of the probe covered at least
    half of (:func:`host_probe.overlapping`)."""
    stalls = [stall for probe in probes for stall in probe["stalls"]]
    steps = list(zip(s.sent_s, s.latencies_s))
    slowest = [steps[k] for k in np.argsort(s.latencies_s)[::-1][:SLOWEST_KEPT]]
    counts = {"slowest_half_stalled": host_probe.overlapping(slowest, stalls)}
    for slow_s in SLOW_STEP_S:
        slow = [step for step in steps if step[1] >= slow_s]
        counts[f"steps_over_{slow_s * 1e3:g}ms"] = len(slow)
        counts[f"of_which_half_stalled_{slow_s * 1e3:g}ms"] = sum(host_probe.overlapping(slow, stalls))
    return counts | {"cpus": [{k: v for k, v in probe.items() if k != "stalls"} | {"stalls": len(probe["stalls"])}
                              for probe in probes]}


def fly(session, scenario, vehicle, clock: str, duration_s: float, probe_host: bool = False,
        ours: tuple[int, ...] = ()) -> dict:
    """One flight over Zenoh: the link's latency, its counts and the allocator's stage times (and with
    ``probe_host``, the machine's own stalls beside it: :mod:`host_probe`); ``ours``: the pids of the bench's other
    processes (the allocator, the burners), so that the share of CPU time other processes took can be told."""
    link = ZenohLink(session, vehicle, "bench", clock=clock)
    probes = []
    try:
        if not link.wait_for_allocator(15.0):
            raise SystemExit("bench_loop: the allocator did not come up")
        if not link.wait_until_free(5.0):   # as mpca-sim does: the last flight's run may still own the id
            raise SystemExit(f"bench_loop: run {link.busy_with()} still owns the vehicle id")
        if probe_host:   # a lockstep flight ends sooner than its duration; the probes outlast the slowest one
            probes = host_probe.start(duration_s + 5.0, sorted(os.sched_getaffinity(0)))
        pids = (os.getpid(), *ours, *(probe.pid for probe in probes))
        before, ours_before = cpu_jiffies(), process_jiffies(pids)
        result = run(scenario, link, vehicle=vehicle, duration_s=duration_s)
        after, s = cpu_jiffies(), link.stats
        steal, other = steal_share(before, after), other_share(before, after, process_jiffies(pids) - ours_before)
        timing = next((json.loads(r.ok.payload.to_bytes()) for r in session.get(keys.timing("bench"), timeout=5.0)
                       if r.ok is not None), {})
        slowest = np.argsort(s.latencies_s)[::-1][:SLOWEST_KEPT]
        return percentiles(s.latencies_s) | {
            "slowest_steps": [[s.sequences[k], round(s.latencies_s[k] * 1e3, 3)] for k in slowest],
            "allocator_slowest": timing.get("slowest", []),
            "late": s.late, "late_steps": list(s.late_steps), "lost": s.lost, "deadline_misses": s.deadline_misses,
            "fallbacks": s.fallbacks, "wall_s": result.wall_time_s, "allocator_stages_us": timing.get("stages", {}),
            "rehearsals": timing.get("rehearsals"), "host_steal_share": steal, "other_processes_share": other,
            "simulator_stages_ms": {"encode": percentiles(s.encode_s), "wake": percentiles(s.wake_s)}} | (
            {"host_probe": host_stalls(host_probe.collect(probes, stop=True), s)} if probes else {})
    finally:
        for probe in probes:
            if probe.poll() is None:
                probe.kill()
                probe.wait()
        link.close()


def configuration(args, scenario, vehicle, load: int, rt_priority) -> dict:
    """Both flights with ``load`` burners and the allocator (and this process) at ``rt_priority``."""
    groups = {s.group: s.omega_n_rad_s for s in vehicle.surfaces}
    actuators = f"{vehicle.surfaces[0].zeta:g},{groups['wing']:g},{groups['tail']:g},{groups['body']:g}"
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    bench_s = args.lockstep_duration + args.realtime_duration + 60.0
    report = {"load": load, "rt_priority": rt_priority}
    if args.probe_host:   # before anything of the configuration runs: the machine's own speed after a sleep
        report["host_speed"] = host_speed.measure()
    burners = start_burners(load, bench_s, own_sessions=not args.one_session)
    daemon = subprocess.Popen(allocator_command(endpoint, actuators, rt_priority, args), cwd=ROOT)
    try:
        # as mpca-sim does in every configuration (the switch interval; the options asked for)
        report["warnings"] = realtime.apply(argparse.Namespace(
            sched_slice_us=args.sched_slice_us, rt_priority=rt_priority, cpu=args.cpu, lock_memory=args.lock_memory,
            cpu_latency_us=args.cpu_latency_us))
        session = open_session("peer", connect=[endpoint], config_file=args.zenoh_config)
        try:
            for clock, duration in (("lockstep", args.lockstep_duration), ("realtime", args.realtime_duration)):
                report[clock] = fly(session, scenario, vehicle, clock, duration, args.probe_host,
                                    (daemon.pid, *(burner.pid for burner in burners)))
        finally:
            session.close()
    finally:
        for process in (daemon, *burners):
            process.terminate()
        for process in (daemon, *burners):
            process.wait(10)
        if rt_priority is not None:   # back to normal for what follows in this process
            realtime.normal_priority()
    report["realtime_over_lockstep_cost"] = stage_cost_ratio(report["lockstep"], report["realtime"])
    return report


def stage_cost_ratio(lockstep: dict, realtime_flight: dict) -> float | None:
    """The allocator's step (its stages' p50s added) in the real-time flight over the lockstep one: the same code
    on the same demands, once back to back and once after a 20 ms sleep each (``tools/host_speed.py`` measures the
    machine's part of it). None without the stages of both."""
    costs = [sum(stage["p50_us"] for stage in flight["allocator_stages_us"].values())
             for flight in (lockstep, realtime_flight)]
    return costs[1] / costs[0] if all(costs) else None


def _row(name: str, r: dict) -> str:
    return (f"{name:<32} {r['steps']:>6} " + " ".join(f"{r[k]:>7.3f}" for k in ("p50_ms", "p99_ms", "p999_ms",
                                                                                "max_ms")))


def print_report(report: dict) -> None:
    print(f"scenario {report['scenario']}; demand->command latency over Zenoh on loopback; "
          + ", ".join(f"{name} {value}" for name, value in report["options"].items()))
    print(f"{'configuration, path':<32} {'steps':>6} {'p50 ms':>7} {'p99 ms':>7} {'p99.9':>7} {'max ms':>7}  notes")
    for c in report["configurations"]:
        name = f"load {c['load']}, " + ("no priority" if c["rt_priority"] is None else f"FIFO {c['rt_priority']}")
        for clock in ("lockstep", "realtime"):
            r = c[clock]
            late = f" (steps {', '.join(map(str, r['late_steps']))})" if r["late_steps"] else ""
            print(_row(f"{name:<22} {clock}", r) + f"  late {r['late']}{late}, lost {r['lost']}, "
                  f"deadline misses {r['deadline_misses']}, fallbacks {r['fallbacks']}, "
                  f"host steal {r['host_steal_share']:.1%}, other processes {r['other_processes_share']:.1%}")
            stages = r["allocator_stages_us"]
            if stages:
                print(f"{'':<32} allocator p50/p99 us: " + ", ".join(
                    f"{k} {v['p50_us']:.0f}/{v['p99_us']:.0f}" for k, v in stages.items())
                      + f"; simulator encode {r['simulator_stages_ms']['encode']['p50_ms'] * 1e3:.0f} us, "
                      f"wake {r['simulator_stages_ms']['wake']['p50_ms'] * 1e3:.0f} us"
                      + (f"; {c['realtime_over_lockstep_cost']:.2f}x the lockstep step"
                         if clock == "realtime" and c.get("realtime_over_lockstep_cost") else ""))
            print(f"{'':<32} slowest ms: " + ", ".join(
                f"{ms:.1f} (step {k}{', half in a host stall' if stalled else ''})" for (k, ms), stalled in zip(
                    r["slowest_steps"], r.get("host_probe", {}).get("slowest_half_stalled", [False] * SLOWEST_KEPT)))
                  + "; the allocator's: " + ", ".join(
                      f"{a['total_us'] / 1e3:.1f} (step {a['sequence']}, on CPU {a['on_cpu_us'] / 1e3:.1f}, "
                      f"lock {a['lock_wait_us'] / 1e3:.1f}"
                      + (f" held by {a['lock_held_by']})" if a["lock_wait_us"] >= 1e3 else ")")
                      for a in r["allocator_slowest"][:3]))
            speed = c.get("host_speed")
            if speed and clock == "lockstep":
                print(f"{'':<32} host speed before: {speed['after_sleep_us_per_chunk']:.1f} us per chunk after a 20 ms "
                      f"sleep, {speed['busy_us_per_chunk']:.1f} busy ({speed['slowdown_after_sleep']:.2f}x)")
            probe = r.get("host_probe")
            if probe:
                print(f"{'':<32} host probe: " + ", ".join(
                    f"CPU {c['cpu']} max {c['max_ms']:.1f} ms, {c['stalls']} stalls" for c in probe["cpus"]) + "; "
                      + ", ".join(f"steps over {ms:g} ms {probe[f'steps_over_{ms:g}ms']} "
                                  f"({probe[f'of_which_half_stalled_{ms:g}ms']} at least half in a stall)"
                                  for ms in (t * 1e3 for t in SLOW_STEP_S)))
    for name in ("inprocess_wire_step", "allocator_step"):
        print(_row(name, report[name]))
    print(f"wire overhead (codec + monitor), p50 of the paired differences: {report['wire_overhead_p50_ms'] * 1e3:.0f} us")


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter, epilog=__doc__)
    parser.add_argument("--scenario", default="T2-6", help="paper case (default: %(default)s)")
    parser.add_argument("--lockstep-duration", type=float, default=50.0, help="s (default: %(default)s)")
    parser.add_argument("--realtime-duration", type=float, default=50.0, help="s (default: %(default)s)")
    parser.add_argument("--load", type=int, default=0, metavar="K", help="CPU-burning processes (default: 0)")
    parser.add_argument("--rt-priority", type=int, default=None, metavar="N",
                        help="SCHED_FIFO priority of the allocator and the simulator (default: none)")
    parser.add_argument("--sched-slice-us", type=int, default=realtime.SCHED_SLICE_US, metavar="US",
                        help="fair-scheduler slice of both, as their CLIs ask (0: no request; default: %(default)s)")
    parser.add_argument("--rehearse-ms", type=float, default=REHEARSAL_LEAD_S * 1e3, metavar="MS",
                        help="the allocator's rehearsal lead (0: off; default: %(default)s)")
    parser.add_argument("--cpu", default=None, metavar="LIST", help="CPU affinity of both (default: none)")
    parser.add_argument("--allocator-cpu", default=None, metavar="LIST",
                        help="the allocator's own CPU affinity, e.g. --cpu 0 --allocator-cpu 1: each on its own CPU "
                             "(default: as --cpu)")
    parser.add_argument("--lock-memory", action="store_true", help="mlockall in both")
    parser.add_argument("--cpu-latency-us", type=int, default=None, metavar="US",
                        help="both hold the CPUs within US us of waking (/dev/cpu_dma_latency; 0: idle CPUs poll; "
                             "default: off)")
    parser.add_argument("--one-session", action="store_true",
                        help="run the burners in this bench's session, beside the allocator and the simulator "
                             "(default: each burner in a session of its own)")
    parser.add_argument("--probe-host", action="store_true",
                        help="beside each flight, a 1 ms sleeper on each CPU under SCHED_FIFO 90 "
                             "(tools/host_probe.py): the machine's own stalls, and how many of the flight's slow steps "
                             "were at least half in one; before each configuration, the machine's speed after a "
                             "sleep against a busy thread (tools/host_speed.py, about 6 s)")
    parser.add_argument("--matrix", action="store_true", help="the three configurations " + str(MATRIX))
    parser.add_argument("--zenoh-config", metavar="FILE", type=Path, default=None,
                        help="Zenoh configuration file (JSON5) of both sessions (default: none)")
    parser.add_argument("--json", metavar="FILE", help="write the results as JSON")
    args = parser.parse_args(argv)
    if args.load < 0:
        parser.error("--load must be >= 0")

    scenario = get_scenario(args.scenario)
    vehicle = scenario_vehicle(scenario)
    options = {name: getattr(args, name) for name in OPTIONS}
    report = {"scenario": args.scenario, "options": options, "configurations": [
        configuration(args, scenario, vehicle, load, priority)
        for load, priority in (MATRIX if args.matrix else ((args.load, args.rt_priority),))]}
    paired = PairedLinks(WireLink(vehicle), Allocator(vehicle, "mpca"))
    run(scenario, paired, vehicle=vehicle, duration_s=args.lockstep_duration)
    report["inprocess_wire_step"], report["allocator_step"] = percentiles(paired.wire_s), percentiles(paired.alone_s)
    report["wire_overhead_p50_ms"] = float(np.median(np.subtract(paired.wire_s, paired.alone_s))) * 1e3
    print_report(report)
    if args.json:
        Path(args.json).write_text(json.dumps(report, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
