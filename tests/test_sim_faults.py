"""Seeded link faults and the simulator's own robustness to garbage."""
from __future__ import annotations

import random
import socket
import time

from companion.sim import LinkFaults, SimAutopilot
from companion.sim.faults import FaultyPipe
from companion.sim.fuzz import absurd_message, random_bytes
from companion.sim.gcs import Gcs


def run(pipe: FaultyPipe, n: int = 2000, dt: float = 0.01) -> list[bytes]:
    out = []
    for i in range(n):
        pipe.push(i.to_bytes(4, "big"), i * dt)
        out += pipe.due(i * dt)
    out += pipe.due(1e9)
    return out


def test_same_seed_same_losses_other_seed_other_losses():
    a = run(FaultyPipe(LinkFaults(drop=0.3, seed=4)))
    b = run(FaultyPipe(LinkFaults(drop=0.3, seed=4)))
    c = run(FaultyPipe(LinkFaults(drop=0.3, seed=5)))
    assert a == b and a != c
    assert 0.25 < 1 - len(a) / 2000 < 0.35


def test_outage_window_drops_everything_inside_only():
    p = FaultyPipe()
    p.add_outage(5.0, 8.0)
    got = [int.from_bytes(x, "big") for x in run(p)]
    assert not [i for i in got if 500 <= i < 800]
    assert len(got) == 2000 - 300


def test_reorder_and_duplicate_change_order_and_count():
    got = [int.from_bytes(x, "big") for x in run(FaultyPipe(LinkFaults(reorder=0.2, duplicate=0.1, seed=1)))]
    assert len(got) > 2000 and got != sorted(got) and set(got) == set(range(2000))


def test_corrupt_changes_bytes_and_delay_holds_back():
    p = FaultyPipe(LinkFaults(corrupt=1.0, delay=0.5, seed=3))
    p.push(bytes(20), 0.0)
    assert p.due(0.4) == []
    (x,) = p.due(0.6)
    assert x != bytes(20) and len(x) == 20


def test_simulator_survives_garbage_and_keeps_answering():
    rng = random.Random(7)
    with SimAutopilot("px4") as sim, Gcs(sim.url("gcs")) as gcs:
        gcs.wait_heartbeat()
        raw = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        mav = sim.links["gcs"].mav
        for _ in range(3000):
            if rng.random() < 0.5:
                raw.sendto(random_bytes(rng), ("127.0.0.1", sim.port("gcs")))
            else:
                gcs.conn.write(absurd_message(rng, mav, names=[
                    "COMMAND_LONG", "MISSION_COUNT", "MISSION_ITEM_INT", "MISSION_REQUEST_INT", "PARAM_SET",
                    "PARAM_REQUEST_READ", "SET_POSITION_TARGET_LOCAL_NED", "SET_MODE", "REQUEST_DATA_STREAM",
                    "MISSION_CLEAR_ALL", "HEARTBEAT"]).pack(gcs.conn.mav))
        time.sleep(0.5)
        raw.close()
        assert sim._thread.is_alive()
        assert sim.links["gcs"].stats.rx_bad > 100
        # absurd setpoints addressed to it (non-finite, > 1e6 m) are ignored, as the autopilots do
        before = len(sim.setpoints)
        for bad in (float("nan"), float("inf"), 1e30):
            gcs.conn.mav.set_position_target_local_ned_send(0, 1, 1, 1, 0x0C00, bad, 0, -5, 0, 0, 0, 0, 0, 0, 0, 0)
        assert sim.wait_for(lambda s: s.rejected_setpoints >= 3, timeout=2)
        assert len(sim.setpoints) == before
        assert all(abs(v) <= 1e6 for s in list(sim.setpoints) for v in s.position if v == v)
        # still a working autopilot
        assert gcs.command(512, 242) == 0
