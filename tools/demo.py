#!/usr/bin/env python3
"""`make demo`: the whole system on loopback. Starts the allocator daemon, flies the tail-lock scenario in real
time through it over Zenoh (peer to peer, no router), prints the simulator's summary (tracking errors,
demand->command latency, deadline misses, fallbacks) and the daemon's counters, stops the daemon, and puts
the in-process MOIC baseline on the same case beside it.
"""
from __future__ import annotations

import argparse
import socket
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
SCENARIO = ROOT / "schemas" / "scenarios" / "tail_lock_mid_flight.toml"
RECORDING = ROOT / "out" / "demo.rrd"   # open it with: .venv/bin/rerun out/demo.rrd


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--duration", type=float, default=None, help="seconds to fly (default: the whole 50 s)")
    args = parser.parse_args(argv)
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    RECORDING.parent.mkdir(exist_ok=True)
    duration = [] if args.duration is None else ["--duration", str(args.duration)]
    daemon = subprocess.Popen([sys.executable, "-m", "mpca.service.cli", "--listen", endpoint, "--id", "demo",
                               "--actuators", "0.7,12,8,5", "--log-level", "INFO"], cwd=ROOT)
    try:
        print(f"== allocator daemon pid {daemon.pid} on {endpoint}; flying {SCENARIO.name} in real time", flush=True)
        sim = subprocess.run([sys.executable, "-m", "mpca.sim_client.cli", "--allocator", "zenoh", "--connect", endpoint,
                              "--id", "demo", "--clock", "realtime", "--scenario-file", str(SCENARIO),
                              "--rerun", f"save={RECORDING}", "--no-progress", *duration], cwd=ROOT)
    finally:
        daemon.terminate()
        daemon.wait(10)
    print("== the same case in-process with the static baseline (MOIC), for comparison", flush=True)
    subprocess.run([sys.executable, "-m", "mpca.sim_client.cli", "--allocator", "moic", "--scenario-file", str(SCENARIO),
                    "--no-progress", *duration], cwd=ROOT)
    return sim.returncode


if __name__ == "__main__":
    sys.exit(main())
