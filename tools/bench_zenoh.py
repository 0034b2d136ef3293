#!/usr/bin/env python3
"""Zenoh round trip on loopback alone: a demand-sized sample out, a command-sized one back, per configuration.

Two processes per measurement, as the simulator and the allocator: ``ping`` puts a 400-byte sample on
``bench/<tag>/demand`` and waits until its main thread runs again with the 80-byte answer that ``echo`` puts on
``bench/<tag>/surfaces`` from its subscriber's callback (as the daemon answers on Zenoh's thread). No Python work
on either side beyond that, so the time is Zenoh's transit of both hops plus the thread wake-ups.

Each variant is a Zenoh configuration of both sessions (config keys, the ``ZENOH_RUNTIME`` environment variable, the
publishers' QoS) and how ``ping`` receives (a callback notifying a ``threading.Condition``, as
``sim_client/transport_link.py`` does, or the subscriber's channel read in the waiting thread). The machine's speed
drifts, so the variants run interleaved (A B C ... A B C ...) ``--repeats`` times, and each variant's p50 is
also given as a ratio to the baseline's (the first variant) in the same repeat.

Modes: ``paced`` sleeps 18 ms between round trips (the simulator at 50 Hz: every wake-up is from idle),
``b2b`` sends the next one at once. Every process is bounded in time and stopped by its pid.
"""
from __future__ import annotations

import argparse
import json
import os
import socket
import struct
import subprocess
import sys
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
DEMAND_BYTES, ANSWER_BYTES = 400, 80
WARMUP = 50   # round trips discarded at the start of each measurement

# name -> what differs from the product's sessions: config keys (both sides), environment (both processes; a
# ZENOH_RUNTIME replaces the product's, zenoh_session.RUNTIMES, whole), publisher QoS ("plain": Zenoh's defaults
# instead of STEP_STREAM), how ping receives.
VARIANTS = {
    "base": {},
    "handler": {"receive": "handler"},
    "lowlatency": {"config": {"transport/unicast/lowlatency": True, "transport/unicast/qos/enabled": False}},
    "zenohrt": {"env": {"ZENOH_RUNTIME": "()"}},   # Zenoh's own runtimes: a link read on an RX thread the net one wakes
    "rx1": {"env": {"ZENOH_RUNTIME": "(rx: (worker_threads: 1))"}},
    "onert": {"env": {"ZENOH_RUNTIME": "(app: (worker_threads: 2), rx: (handover: app), tx: (handover: app), "
                                       "acc: (handover: app), net: (handover: app))"}},
    "noshm": {"config": {"transport/shared_memory/enabled": False}},
    "nobatch": {"config": {"transport/link/tx/queue/batching/enabled": False}},
    "plainqos": {"qos": "plain"},
    "samecpu": {"cpus": {"ping": {1}, "echo": {1}}},
    "twocpus": {"cpus": {"ping": {0}, "echo": {1}}},
    "ll+handler": {"receive": "handler",
                   "config": {"transport/unicast/lowlatency": True, "transport/unicast/qos/enabled": False}},
}


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def open_variant_session(variant: dict, role: str, listen=(), connect=()):
    """The product's session (``zenoh_session.session_config``: loopback, no scouting) with the variant's keys,
    after pinning this process where the variant says (before Zenoh starts its threads: they inherit it)."""
    import zenoh
    if role in variant.get("cpus", {}):
        os.sched_setaffinity(0, variant["cpus"][role])
    from mpca.service.zenoh_session import session_config
    config = session_config("peer", listen=list(listen), connect=list(connect))
    for key, value in variant.get("config", {}).items():
        config.insert_json5(key, json.dumps(value))
    return zenoh.open(config)


def publisher_qos(variant: dict) -> dict:
    from mpca.service.zenoh_session import STEP_STREAM
    return {} if variant.get("qos") == "plain" else STEP_STREAM


def echo(args, variant: dict) -> int:
    """The allocator's side: answer each demand from the subscriber's callback with ANSWER_BYTES, its first 4 bytes
    the demand's sequence number."""
    session = open_variant_session(variant, "echo", listen=[args.endpoint])
    answers = session.declare_publisher(f"bench/{args.tag}/surfaces", **publisher_qos(variant))
    tail = bytes(ANSWER_BYTES - 4)

    def on_demand(sample) -> None:
        data = sample.payload.to_bytes()
        answers.put(data[:4] + tail)

    subscriber = session.declare_subscriber(f"bench/{args.tag}/demand", on_demand)
    time.sleep(args.seconds)   # bounded: the parent stops it by pid before, normally
    subscriber.undeclare()
    session.close()
    return 0


class CallbackReceiver:
    """As the simulator's link: the callback stamps the answer and notifies the thread waiting on a Condition."""

    def __init__(self, session, key: str):
        self._cond, self._latest = threading.Condition(), -1
        self._subscriber = session.declare_subscriber(key, self._on_answer)

    def _on_answer(self, sample) -> None:
        sequence = struct.unpack_from("<I", sample.payload.to_bytes())[0]
        with self._cond:
            self._latest = sequence
            self._cond.notify_all()

    def round_trip(self, send, sequence: int, timeout_s: float) -> bool:
        with self._cond:
            send()
            return self._cond.wait_for(lambda: self._latest == sequence, timeout_s)


class HandlerReceiver:
    """The subscriber's own channel, read by the waiting thread (no Python callback on Zenoh's thread)."""

    def __init__(self, session, key: str):
        import zenoh
        self._subscriber = session.declare_subscriber(key, zenoh.handlers.FifoChannel(16))

    def round_trip(self, send, sequence: int, timeout_s: float) -> bool:
        send()
        while True:   # recv has no timeout; the parent's time bound stops a ping whose echo died
            sample = self._subscriber.recv()
            if struct.unpack_from("<I", sample.payload.to_bytes())[0] == sequence:
                return True


def ping(args, variant: dict) -> int:
    """The simulator's side: ``args.count`` round trips after WARMUP; prints the round trips in µs as JSON."""
    from mpca.service import realtime
    sys.setswitchinterval(realtime.SWITCH_INTERVAL_S)
    session = open_variant_session(variant, "ping", connect=[args.endpoint])
    demands = session.declare_publisher(f"bench/{args.tag}/demand", **publisher_qos(variant))
    receiver_class = HandlerReceiver if variant.get("receive") == "handler" else CallbackReceiver
    receiver = receiver_class(session, f"bench/{args.tag}/surfaces")
    body = bytes(DEMAND_BYTES - 4)
    deadline = time.monotonic() + 15.0
    sequence = 0
    while True:   # until the echo answers (its subscriber declared and routed)
        sequence += 1
        if receiver_class is CallbackReceiver and receiver.round_trip(
                lambda: demands.put(struct.pack("<I", sequence) + body), sequence, 0.1):
            break
        if receiver_class is HandlerReceiver:
            demands.put(struct.pack("<I", sequence) + body)
            if receiver._subscriber.try_recv() is not None or _wait_handler(receiver, 0.1):
                break
        if time.monotonic() > deadline:
            raise SystemExit("bench_zenoh ping: no answer from echo")
    while receiver_class is HandlerReceiver and receiver._subscriber.try_recv() is not None:
        pass
    rtts, lost = [], 0
    for _ in range(WARMUP + args.count):
        sequence += 1
        packet = struct.pack("<I", sequence) + body
        start = time.perf_counter()
        if receiver.round_trip(lambda: demands.put(packet), sequence, 1.0):
            rtts.append((time.perf_counter() - start) * 1e6)
        else:
            lost += 1
        if args.period > 0:
            time.sleep(args.period)
    print(json.dumps({"rtt_us": rtts[WARMUP:], "lost": lost}))
    session.close()
    return 0


def _wait_handler(receiver, timeout_s: float) -> bool:
    """Warm-up only: poll the channel for a first answer (sleeping, so no core is taken)."""
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if receiver._subscriber.try_recv() is not None:
            return True
        time.sleep(0.002)
    return False


def measure(name: str, count: int, period_s: float) -> dict:
    """One measurement of a variant: an echo and a ping process with its environment; their pids stopped."""
    variant = VARIANTS[name]
    env = os.environ | variant.get("env", {})
    endpoint, tag = f"tcp/127.0.0.1:{free_port()}", f"{name}{os.getpid()}"
    bound_s = 20.0 + count * (period_s + 0.005)
    common = [sys.executable, __file__, "--variant", name, "--endpoint", endpoint, "--tag", tag]
    echo_process = subprocess.Popen(common + ["--role", "echo", "--seconds", str(bound_s + 5)], env=env, cwd=ROOT)
    try:
        time.sleep(0.3)
        out = subprocess.run(common + ["--role", "ping", "--count", str(count), "--period", str(period_s)],
                             env=env, cwd=ROOT, capture_output=True, text=True, timeout=bound_s)
        if out.returncode != 0:
            raise SystemExit(f"bench_zenoh: ping {name} failed: {out.stderr[-2000:]}")
        return json.loads(out.stdout.strip().splitlines()[-1])
    finally:
        echo_process.terminate()
        try:
            echo_process.wait(5)
        except subprocess.TimeoutExpired:
            echo_process.kill()
            echo_process.wait(5)


def percentiles(values) -> dict:
    import numpy as np
    v = np.asarray(values)
    return {"p50": float(np.percentile(v, 50)), "p99": float(np.percentile(v, 99)),
            "p999": float(np.percentile(v, 99.9)), "max": float(v.max()), "n": int(v.size)}


def calibration_us() -> float:
    """``sum(range(1000))`` in µs, best of 5 (about 22 µs on this machine at full speed)."""
    import timeit
    timer = timeit.Timer("sum(range(1000))")
    return min(timer.repeat(5, 2000)) / 2000 * 1e6


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter, epilog=__doc__)
    parser.add_argument("--variants", default="base,handler,lowlatency",
                        help=f"comma-separated, the first is the baseline; of {', '.join(VARIANTS)}")
    parser.add_argument("--modes", default="paced,b2b", help="paced (18 ms between) and/or b2b")
    parser.add_argument("--count", type=int, default=1000, help="round trips per measurement (default 1000)")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--json", metavar="FILE")
    parser.add_argument("--role", choices=("echo", "ping"), help=argparse.SUPPRESS)
    parser.add_argument("--variant", help=argparse.SUPPRESS)
    parser.add_argument("--endpoint", help=argparse.SUPPRESS)
    parser.add_argument("--tag", help=argparse.SUPPRESS)
    parser.add_argument("--seconds", type=float, default=60.0, help=argparse.SUPPRESS)
    parser.add_argument("--period", type=float, default=0.0, help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.role == "echo":
        return echo(args, VARIANTS[args.variant])
    if args.role == "ping":
        return ping(args, VARIANTS[args.variant])

    names = args.variants.split(",")
    for name in names:
        if name not in VARIANTS:
            parser.error(f"unknown variant {name!r}")
    results = []
    for mode in args.modes.split(","):
        period = {"paced": 0.018, "b2b": 0.0}[mode]
        for repeat in range(args.repeats):
            before = calibration_us()
            row = {name: percentiles(measure(name, args.count, period)["rtt_us"]) for name in names}
            results.append({"mode": mode, "repeat": repeat, "calibration_us": [before, calibration_us()],
                            "variants": row})
            base = row[names[0]]["p50"]
            print(f"{mode} repeat {repeat + 1}  (sum(range(1000)): {before:.0f} / "
                  f"{results[-1]['calibration_us'][1]:.0f} us)", flush=True)
            for name in names:
                r = row[name]
                print(f"  {name:<12} p50 {r['p50']:7.0f}  p99 {r['p99']:7.0f}  p99.9 {r['p999']:7.0f}  "
                      f"max {r['max']:7.0f} us  n {r['n']}  p50/base {r['p50'] / base:.2f}", flush=True)
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
