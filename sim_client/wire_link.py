"""The in-process wire link: the daemon's exact per-packet path (codec, checks, deadline monitor) without a
transport. A Zenoh or MAVLink run in lockstep must give the same numbers as this link, bit for bit: both
quantise the demand and the command to the wire's float32 and run the same monitor."""
from __future__ import annotations

import time

import numpy as np

from mpca.schemas import wire
from mpca.schemas.contract import AllocationResult, Demand, Failure, SolveStatus
from mpca.service.daemon import PacketServer
from mpca.service.monitor import StepMonitor

METHOD_NAMES = {1: "mpca", 2: "moic", 3: "hold"}


def result_from_report(report, m: int) -> AllocationResult:
    """An AllocationResult from a decoded surface-commands report (what a link hands the loop)."""
    return AllocationResult(command_rad=np.asarray(report.command_rad[:m], dtype=float),
                            unallocated=np.asarray(report.unallocated, dtype=float),
                            saturation=np.asarray(report.saturation[:m], dtype=np.uint8), status=SolveStatus.SOLVED,
                            iterations=report.iterations, method=METHOD_NAMES.get(report.method, "unknown"),
                            compute_time_s=report.compute_time_us * 1e-6)


class WireLink:
    """``step``/``set_failure`` through encode → :class:`PacketServer` → encode → decode, in this process."""

    def __init__(self, vehicle, method: str = "mpca", budget_s: float = 0.02, run_id: int = 1):
        self.vehicle, self.run_id, self.sequence = vehicle, run_id, -1
        self.server = PacketServer(StepMonitor(vehicle, budget_s=budget_s, method=method))
        self.server.monitor.warm_up()   # as the daemon does before it serves

    def set_failure(self, failure: Failure) -> None:
        self.server.failure(wire.encode_failure(failure, run_id=self.run_id, time_usec=0))

    def step(self, demand: Demand) -> AllocationResult:
        self.sequence += 1
        packet = wire.encode_demand(demand, run_id=self.run_id, sequence=self.sequence,
                                    time_usec=int(self.sequence * 20_000), new_run=self.sequence == 0, lockstep=True)
        outcome = self.server.demand(packet, time.perf_counter())
        report = wire.decode_commands(wire.parse_packet(self.server.commands_packet(outcome))[0])
        return result_from_report(report, self.vehicle.m)
