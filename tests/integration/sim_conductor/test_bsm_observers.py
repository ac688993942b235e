"""The conductor's per-vehicle BSM keys over a real router: an observer subscribed to them gets every BSM."""

from __future__ import annotations

import threading
import time

from mindcavs_proto import BSM, Keys, decode, load_scenario
from mindcavs_proto.bus import open_session
from sim_conductor.node import Conductor


def test_an_observer_of_the_bsm_keys_gets_each_vehicles_bsm_of_every_step(zenoh_settings, tmp_path):
    keys = Keys(zenoh_settings.region)
    scenario = load_scenario("S1").model_copy(update={"timeout_s": 2.0})
    got: list[BSM] = []
    lock = threading.Lock()

    def on_sample(sample):
        with lock:
            got.append(decode(BSM, sample.payload.to_bytes()))

    with open_session(zenoh_settings) as observer, open_session(zenoh_settings) as session:
        subscriber = observer.declare_subscriber(keys.bsm_all(), on_sample)
        conductor = Conductor(session, keys, control_timeout_s=0.2, start_timeout_s=0.2, status_timeout_s=0.2)
        try:
            time.sleep(0.5)  # the conductor's session learns of the subscriber
            # no agents: every vehicle is marked failed and keeps its initial targets; the world still steps
            entry = conductor.run_once(scenario, "ia", 0, tmp_path)
            time.sleep(0.5)
        finally:
            conductor.close()
        subscriber.undeclare()
    steps = entry["steps"]
    with lock:
        by_vehicle = {v: sorted(b.step for b in got if b.vehicle_id == v) for v in ("V1", "V2")}
    for vehicle_id, seen in by_vehicle.items():
        assert seen == list(range(steps)), (vehicle_id, seen[:5], steps)
