"""The in-process wire link: the daemon's exact per-packet path (codec, checks, deadline monitor) without a
transport. A Zenoh or MAVLink run in lockstep must give the same numbers as this link, bit for bit: both
quantise the demand and the command to the wire's float32 and run the same monitor."""
from __future__ import annotations

import time

import numpy as np

from mpca.schemas import wire
from mpca.schemas.contract import SAMPLE_PERIOD_S, AllocationResult, Demand, Failure, FailureKind
from mpca.service.monitor import FallbackChain, StepMonitor
from mpca.service.packets import PacketServer

class WireLink:
    """``step``/``set_failure`` through encode → :class:`PacketServer` → encode → decode, in this process."""

    def __init__(self, vehicle, method: str = "mpca", budget_s: float = SAMPLE_PERIOD_S, run_id: int = 1):
        self.vehicle, self.run_id, self.sequence = vehicle, run_id, -1
        self.server = PacketServer(StepMonitor(vehicle, lambda: FallbackChain.default(vehicle, method), budget_s))
        self.server.monitor.warm_up()   # as the daemon does before it serves
        self.failure_mask = 0           # the failures reported, sent with every demand as a transport link does

    def set_failure(self, failure: Failure) -> None:
        bit = 1 << failure.surface
        self.failure_mask = self.failure_mask & ~bit if failure.kind == FailureKind.NONE else self.failure_mask | bit
        self.server.failure(wire.encode_failure(failure, run_id=self.run_id, time_usec=0))

    def step(self, demand: Demand) -> AllocationResult:
        self.sequence += 1
        packet = wire.encode_demand(demand, run_id=self.run_id, sequence=self.sequence,
                                    time_usec=round(self.sequence * SAMPLE_PERIOD_S * 1e6), new_run=self.sequence == 0, lockstep=True,
                                    failure_mask=self.failure_mask)
        outcome = self.server.demand(packet, time.perf_counter())
        report = wire.decode_commands_packet(self.server.commands_packet(outcome))
        return report.to_result(self.vehicle.m)
