"""The simulator's transport link against the daemon's per-packet logic in this thread (no sockets): the failures in
force are re-established after a restart, seen or not, and an unconfirmed answer is never used; a run that owns
the vehicle id keeps the link from sending. And the Zenoh configuration's precedence (service/zenoh_session.py)."""
from __future__ import annotations

import gc
import json
import os
import subprocess
import sys
import time

import numpy as np
import pytest
import zenoh

from mpca.schemas import wire
from mpca.schemas.contract import LOCK_HALF_BAND_RAD, Demand, Failure, FailureKind
from mpca.schemas.vehicle import load_vehicle
from mpca.service import cli as daemon_cli
from mpca.service.monitor import FallbackChain, StepMonitor
from mpca.service.packets import PacketServer
from mpca.service.zenoh_session import LOW_LATENCY, PROJECT_DEFAULTS, RECONNECT, session_config
from mpca.sim_client import cli as sim_cli
from mpca.sim_client import transport_link
from mpca.sim_client.transport_link import TransportLink

from .conftest import free_port

VEHICLE = load_vehicle()
G = VEHICLE.effectiveness()
LOCK = Failure(surface=2, kind=FailureKind.LOCKED, position_rad=np.radians(-1.5))


def fresh_server() -> PacketServer:
    """A just-started allocator: warmed up, no failure in force."""
    server = PacketServer(StepMonitor(VEHICLE, lambda: FallbackChain.default(VEHICLE)))
    server.monitor.warm_up()
    return server


class LoopbackLink(TransportLink):
    """A TransportLink whose transport hands packets straight to a PacketServer and its answers straight back."""

    name = "loopback"

    def __init__(self, server: PacketServer, **kw):
        super().__init__(VEHICLE, **kw)
        self.server, self.demands, self.failures_sent = server, 0, 0
        self.set_alive(True)

    def send_demand(self, packet: bytes) -> None:
        self.demands += 1
        outcome = self.server.demand(packet, time.perf_counter())
        if outcome is not None:
            self.deliver_commands(wire.decode_commands(wire.parse_packet(self.server.commands_packet(outcome))[0]))

    def send_failure(self, packet: bytes) -> None:
        self.failures_sent += 1
        self.server.failure(packet)
        self.publish_status()

    def publish_status(self) -> None:
        self.deliver_status(wire.decode_status(wire.parse_packet(self.server.status_packet())[0]))


def demand(k: int) -> Demand:
    y = G @ np.radians([2, -1, 3, 0, 1, 5]) * np.sin(0.2 * k)
    return Demand(y_des=y, effectiveness=G, preview=np.tile(y, (10, 1)),
                  actuator_state=np.concatenate([VEHICLE.preferred_rad, np.zeros(6)]))


def in_band(result) -> bool:
    return abs(result.command_rad[2] - LOCK.position_rad) <= LOCK_HALF_BAND_RAD + 1e-6


def test_after_a_restart_nobody_saw_the_unconfirmed_answer_is_held_and_the_failures_sent_again():
    link = LoopbackLink(fresh_server())
    link.set_failure(LOCK)
    assert all(in_band(link.step(demand(k))) and link.step(demand(k)).method != "failure_unconfirmed"
               for k in range(3))
    link.server = fresh_server()                   # restarted with no liveliness change seen: it knows no failure
    held = link.step(demand(3))
    assert held.method == "failure_unconfirmed" and in_band(held) and link.stats.unconfirmed == 1
    sent = link.failures_sent
    resumed = link.step(demand(4))
    assert link.failures_sent == sent + 1 and resumed.method == "mpca" and in_band(resumed)
    assert link.server.monitor.failure_mask == 1 << 2


def test_after_a_restart_the_link_saw_the_failures_go_again_before_the_first_demand():
    link = LoopbackLink(fresh_server())
    link.set_failure(LOCK)
    link.step(demand(0))
    link.set_alive(False)
    assert link.step(demand(1)).method == "allocator_away"   # lockstep waits a little, then holds
    link.server = fresh_server()
    link.set_alive(True)
    resumed = link.step(demand(2))
    assert resumed.method == "mpca" and in_band(resumed) and link.stats.unconfirmed == 0
    (outage,) = link.stats.outages
    assert outage.lost_unix_s <= outage.back_unix_s <= outage.resumed_unix_s and link.stats.failure_resends == 1


def test_a_status_lacking_a_failure_in_force_makes_the_link_send_it_again(monkeypatch):
    monkeypatch.setattr(transport_link, "FAILURE_SETTLE_S", 0.0)
    link = LoopbackLink(fresh_server())
    link.set_failure(LOCK)
    link.step(demand(0))
    link.server.monitor.set_failure(Failure(surface=2, kind=FailureKind.NONE))   # lost there, somehow
    link.publish_status()
    sent = link.failures_sent
    assert in_band(link.step(demand(1))) and link.failures_sent == sent + 1


def test_while_another_run_owns_the_vehicle_id_the_link_holds_and_sends_nothing():
    server = fresh_server()
    link = LoopbackLink(server, clock="realtime")
    link.step(demand(0))
    other = LoopbackLink(server, run_id=link.run_id + 1, clock="realtime")
    other.publish_status()
    assert other.busy_with() == link.run_id and not other.wait_until_free(0.05)
    other.sequence = 0                               # past its first step: no wait for the vehicle id
    assert other.step(demand(1)).method == "run_busy" and other.demands == 0 and other.stats.locked_out == 1


def test_a_zenoh_config_file_is_under_the_command_line_and_over_the_project_defaults(tmp_path):
    file = tmp_path / "zenoh.json5"
    file.write_text(json.dumps({"mode": "router", "listen": {"endpoints": ["tcp/127.0.0.2:7447"]},
                                "scouting": {"multicast": {"enabled": True}}, "transport": {"link": {"tx": {
                                    "lease": 5000}}}, "metadata": {"name": "from the file"}}))
    config = session_config("peer", listen=["tcp/127.0.0.1:7500"], config_file=file)
    got = {key: json.loads(config.get_json(key)) for key in ("mode", "listen/endpoints", "scouting/multicast/enabled",
                                                             "scouting/gossip/enabled", "transport/link/tx/lease",
                                                             "connect/retry", "metadata")}
    assert got == {"mode": "peer", "listen/endpoints": ["tcp/127.0.0.1:7500"], "scouting/multicast/enabled": False,
                   "scouting/gossip/enabled": False, "transport/link/tx/lease": 5000, "connect/retry": RECONNECT,
                   "metadata": {"name": "from the file"}}
    plain = session_config("client", connect=["tcp/127.0.0.1:7500"])
    assert json.loads(plain.get_json("transport/link/tx/lease")) == PROJECT_DEFAULTS["transport/link/tx/lease"]
    with pytest.raises(ValueError, match="missing.json5"):
        session_config(config_file=tmp_path / "missing.json5")


def transport(config) -> dict:
    return {key: json.loads(config.get_json(key)) for key in LOW_LATENCY}


def test_sessions_use_the_low_latency_transport_unless_a_file_says_lowlatency(tmp_path):
    assert transport(session_config("peer")) == LOW_LATENCY == {"transport/unicast/lowlatency": True,
                                                                "transport/unicast/qos/enabled": False}
    other = tmp_path / "other.json5"
    other.write_text('{ metadata: { name: "no transport here" } }')
    assert transport(session_config("peer", config_file=other)) == LOW_LATENCY
    standard = tmp_path / "standard.json5"
    standard.write_text("{ transport: { unicast: { lowlatency: false } } }   // Zenoh's default, written out")
    assert transport(session_config("peer", config_file=standard)) == {"transport/unicast/lowlatency": False,
                                                                       "transport/unicast/qos/enabled": True}


@pytest.mark.parametrize("listener_standard", [True, False])
def test_a_peer_on_the_standard_transport_talks_to_a_low_latency_one(tmp_path, listener_standard):
    standard = tmp_path / "standard.json5"
    standard.write_text("{ transport: { unicast: { lowlatency: false } } }")
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    files = (standard, None) if listener_standard else (None, standard)
    listener = zenoh.open(session_config("peer", listen=[endpoint], config_file=files[0]))
    connector = zenoh.open(session_config("peer", connect=[endpoint], config_file=files[1]))
    try:
        got = []
        subscriber = listener.declare_subscriber("mpca/test/interop", lambda s: got.append(s.payload.to_bytes()))
        deadline = time.monotonic() + 5.0
        while not got and time.monotonic() < deadline:   # until the subscription has reached the connector
            connector.put("mpca/test/interop", b"sample")
            time.sleep(0.05)
        assert got and got[0] == b"sample"
        subscriber.undeclare()
    finally:
        connector.close()
        listener.close()


def test_both_commands_refuse_a_zenoh_config_they_cannot_read(tmp_path, capsys):
    bad = tmp_path / "bad.json5"
    bad.write_text("{ mode: ")
    assert daemon_cli.main(["--zenoh-config", str(bad), "--listen", "tcp/127.0.0.1:1"]) == 2
    assert "bad.json5" in capsys.readouterr().err
    assert sim_cli.main(["--scenario", "T1-1", "--allocator", "zenoh", "--zenoh-config", str(bad)]) == 2
    assert "bad.json5" in capsys.readouterr().err


def test_the_collector_is_off_while_a_command_is_awaited_and_back_on_after():
    """A collection started by the receiving thread would hold the command back: the link keeps the collector off
    from sending the demand to receiving its command, and leaves it as it found it (on, or off)."""
    seen = []

    class Watching(LoopbackLink):
        def send_demand(self, packet: bytes) -> None:
            seen.append(gc.isenabled())
            super().send_demand(packet)

    link = Watching(fresh_server())
    assert gc.isenabled()
    link.step(demand(0))
    assert seen == [False] and gc.isenabled()
    gc.disable()
    try:
        link.step(demand(1))
        assert seen == [False, False] and not gc.isenabled()
    finally:
        gc.enable()


# In a child: two sessions as the project opens them, a sample from one to the other over their link, and the
# names of the threads Zenoh started.
RUNTIME_CHILD = """
import json, os, sys, threading
from mpca.service.zenoh_session import open_session
listener = open_session("peer", listen=[sys.argv[1]])
got = threading.Event()
subscriber = listener.declare_subscriber("runtime/probe", lambda sample: got.set())
talker = open_session("peer", connect=[sys.argv[1]])
for _ in range(100):
    talker.put("runtime/probe", b"x")
    if got.wait(0.05):
        break
names = sorted({open(f"/proc/self/task/{t}/comm").read().strip().rstrip("0123456789").rstrip("-")
                for t in os.listdir("/proc/self/task")})
talker.close(); listener.close()
print(json.dumps({"received": got.is_set(), "threads": names}))
"""


@pytest.mark.parametrize("environment", [None, "()"])
def test_a_link_is_read_on_the_net_runtime_unless_the_environment_says_otherwise(environment):
    """service/zenoh_session.py hands Zenoh's RX runtime over to its net runtime (no thread of its own, so no
    extra wake-up per sample); an explicit ZENOH_RUNTIME (here Zenoh's own defaults) wins."""
    env = {k: v for k, v in os.environ.items() if k != "ZENOH_RUNTIME"}
    if environment is not None:
        env["ZENOH_RUNTIME"] = environment
    out = subprocess.run([sys.executable, "-c", RUNTIME_CHILD, f"tcp/127.0.0.1:{free_port()}"], env=env,
                         capture_output=True, text=True, timeout=60, check=True)
    got = json.loads(out.stdout)
    assert got["received"]
    assert "net" in got["threads"]
    assert ("rx" in got["threads"]) == (environment is not None), got["threads"]
