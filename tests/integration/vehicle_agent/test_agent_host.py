"""One vehicle-agent process driving three vehicles over a real router: each answers every tick with controls signed
by its own key, the process checks the conductor's signature on ticks, and one vehicle's failures leave the others
driving. The test plays the conductor."""

from __future__ import annotations

import logging
import os
import queue
import subprocess
import sys
import time
from pathlib import Path

import pytest
from mindcavs_proto import BSM, Control, Keys, Tick, bus, decode
from mindcavs_proto.security import (
    OPEN,
    Participant,
    Role,
    identity_files,
    issue_deployment,
    load_identity,
    load_verifier,
    verify_attached,
)
from vehicle_agent.host import AgentHost, hosted_identities, make_nodes, worker_thread_count
from vehicle_agent.settings import AgentSettings

from .conftest import DT_S, make_run, stop

HOSTED = ("V1", "V2", "V3")


@pytest.fixture
def keys_dir(tmp_path) -> Path:
    folder = tmp_path / "keys"
    issue_deployment(folder, [*(Participant(v, Role.VEHICLE) for v in HOSTED),
                              Participant("sim-conductor", Role.CONDUCTOR), Participant("mec-1", Role.MEC)])
    return folder


def _conductor(keys_dir: Path):
    files = identity_files(keys_dir, "sim-conductor")
    return load_identity(str(files.key_file), str(files.cert_file), str(files.trust_bundle))


class Conductor:
    """Publishes signed ticks of a run (every scenario vehicle at constant speed) and collects raw controls."""

    def __init__(self, session, keys: Keys, run, identity) -> None:
        self.session, self.keys, self.run, self.identity = session, keys, run, identity
        self.controls: queue.Queue = queue.Queue()
        self._sub = session.declare_subscriber(keys.control_all(), self._on_control)

    def _on_control(self, sample) -> None:
        attachment = sample.attachment.to_bytes() if sample.attachment is not None else None
        self.controls.put((str(sample.key_expr).rsplit("/", 1)[-1], sample.payload.to_bytes(), attachment))

    def tick(self, step: int, *, signed: bool = True) -> None:
        bsms = tuple(
            BSM(vehicle_id=v.vehicle_id, step=step, sim_time_s=round(step * DT_S, 6),
                x_m=v.x_m + v.speed_mps * step * DT_S, y_m=(v.lane - 1) * self.run.scenario.road.lane_width_m,
                speed_mps=v.speed_mps, heading_rad=0.0, lane=v.lane)
            for v in self.run.scenario.vehicles
        )
        tick = Tick(run_id=self.run.run_id, step=step, sim_time_s=round(step * DT_S, 6), bsms=bsms,
                    run=self.run if step == 0 else None)
        bus.publish(self.session, self.keys.tick(), tick, identity=self.identity if signed else OPEN,
                    kind="tick" if signed else None)

    def step_controls(self, step: int, expected: set[str], timeout_s: float = 15.0) -> dict[str, tuple]:
        """Publish tick `step`; return {vehicle: (Control, payload, attachment)} once every expected one came."""
        self.tick(step)
        got: dict[str, tuple] = {}
        deadline = time.monotonic() + timeout_s
        while set(got) != expected:
            vehicle_id, payload, attachment = self.controls.get(timeout=max(0.01, deadline - time.monotonic()))
            control = decode(Control, payload)
            if control.step == step:
                got[vehicle_id] = (control, payload, attachment)
        return got

    def close(self) -> None:
        self._sub.undeclare()


def _wait_alive(session, keys: Keys, vehicles, proc=None, timeout_s: float = 30.0) -> None:
    wanted = {keys.alive("vehicle-agent", v) for v in vehicles}
    deadline = time.monotonic() + timeout_s
    while not wanted <= bus.alive_instances(session, keys.alive_all("vehicle-agent"), timeout_s=0.5):
        if proc is not None and proc.poll() is not None:
            raise AssertionError(f"vehicle-agent exited early with status {proc.returncode}")
        assert time.monotonic() < deadline, f"not alive within {timeout_s} s: {wanted}"
        time.sleep(0.1)


def _agent_env(zenoh_settings, **env: str) -> dict[str, str]:
    environ = {k: v for k, v in os.environ.items() if not k.startswith("AGENT_")}
    environ.update(AGENT_ZENOH_CONNECT=zenoh_settings.zenoh_connect, AGENT_REGION=zenoh_settings.region,
                   PYTHONUNBUFFERED="1", **env)
    return environ


def test_one_process_answers_every_tick_for_three_vehicles_each_signed_by_its_own_key(
    zenoh_settings, zenoh_session, keys_dir, tmp_path,
):
    keys = Keys(zenoh_settings.region)
    log_path = tmp_path / "vehicle-agents.log"
    with log_path.open("wb") as log:
        proc = subprocess.Popen(
            [sys.executable, "-m", "vehicle_agent", "--vehicles", ",".join(HOSTED)],
            env=_agent_env(zenoh_settings, AGENT_KEYS_DIR=str(keys_dir)), stdout=log, stderr=subprocess.STDOUT,
        )
    conductor = Conductor(zenoh_session, keys, make_run("ia", scenario="S4"), _conductor(keys_dir))
    try:
        _wait_alive(zenoh_session, keys, HOSTED, proc)
        verifier = load_verifier(keys_dir / "trust.json")
        for step in range(4):
            controls = conductor.step_controls(step, set(HOSTED))
            for vehicle_id, (control, payload, attachment) in controls.items():
                assert control.vehicle_id == vehicle_id and control.status == "cruising"
                verdict = verify_attached(verifier, "control", payload, attachment, vehicle_id)
                assert verdict.ok, (vehicle_id, verdict)
                assert verdict.certificate.subject == vehicle_id  # its own key, not a sibling's
        # the process checks the conductor's signature once for all its vehicles: an unsigned tick moves none
        conductor.tick(4, signed=False)
        time.sleep(1.0)
        assert conductor.controls.empty()
        assert set(conductor.step_controls(4, set(HOSTED))) == set(HOSTED)
        assert "unsigned" in log_path.read_text()
    finally:
        conductor.close()
        code = stop(proc)
    log_text = log_path.read_text()
    assert code == 0, log_text
    assert "drives 3 vehicles in this process: V1, V2, V3" in log_text
    assert log_text.count("ended (agent stopped)") == 3


def test_a_vehicle_that_is_background_traffic_in_the_run_stays_idle_while_its_siblings_drive(
    zenoh_settings, zenoh_session, keys_dir, tmp_path,
):
    keys = Keys(zenoh_settings.region)
    log_path = tmp_path / "vehicle-agents.log"
    run = make_run("ia", scenario="S4")
    vehicles = tuple(type(v).model_validate({**v.model_dump(), "connected": False, "goal": "keep lane"})
                     if v.vehicle_id == "V3" else v for v in run.scenario.vehicles)
    run = run.model_copy(update={"scenario": run.scenario.model_copy(update={"vehicles": vehicles})})
    with log_path.open("wb") as log:
        proc = subprocess.Popen(
            [sys.executable, "-m", "vehicle_agent", "--vehicles", ",".join(HOSTED)],
            env=_agent_env(zenoh_settings, AGENT_KEYS_DIR=str(keys_dir)), stdout=log, stderr=subprocess.STDOUT,
        )
    conductor = Conductor(zenoh_session, keys, run, _conductor(keys_dir))
    try:
        _wait_alive(zenoh_session, keys, HOSTED, proc)
        for step in range(3):
            assert set(conductor.step_controls(step, {"V1", "V2"})) == {"V1", "V2"}
        time.sleep(0.5)  # a control of V3's would have come with its siblings'
        late = []
        while not conductor.controls.empty():
            late.append(conductor.controls.get()[0])
        assert "V3" not in late
    finally:
        conductor.close()
        code = stop(proc)
    log_text = log_path.read_text()
    assert code == 0, log_text
    assert "V3" in log_text and "background traffic" in log_text


@pytest.mark.parametrize("worker_threads", [0, 1, 2])  # a thread per vehicle; all three on one; split 2 + 1
def test_a_failing_vehicle_does_not_stop_its_siblings(zenoh_settings, zenoh_session, keys_dir, caplog,
                                                      worker_threads):
    """In-process host: V2's policy always raises (it falls back each step), V3 fails a whole step once."""
    keys = Keys(zenoh_settings.region)
    settings = AgentSettings(vehicles=",".join(HOSTED), keys_dir=str(keys_dir), worker_threads=worker_threads,
                             zenoh_connect=zenoh_settings.zenoh_connect, region=zenoh_settings.region)
    identities = hosted_identities(settings)
    caplog.set_level(logging.INFO, logger="vehicle_agent")
    with bus.open_session(settings) as session:
        nodes = make_nodes(dict.fromkeys(HOSTED, session), keys, settings, identities)
        by_id = {n.vehicle_id: n for n in nodes}

        def broken_policy(*_args):
            raise RuntimeError("policy bug")

        by_id["V2"]._policy = broken_policy
        handle_v3 = by_id["V3"]._handle_tick

        def broken_once(tick, reply_deadline=None):
            if tick.step == 2:
                raise RuntimeError("step bug")
            handle_v3(tick, reply_deadline)

        by_id["V3"]._handle_tick = broken_once
        host = AgentHost(session, keys, nodes, tick_identity=identities["V1"],
                         groups=worker_thread_count(settings), reply_wait_s=settings.reply_wait_wall_s)
        assert len(host.groups) == worker_threads
        conductor = Conductor(zenoh_session, keys, make_run("ia", scenario="S4"), _conductor(keys_dir))
        try:
            _wait_alive(zenoh_session, keys, HOSTED)
            statuses = {}
            for step in range(5):
                expected = {"V1", "V2"} if step == 2 else set(HOSTED)
                controls = conductor.step_controls(step, expected)
                statuses[step] = {v: c.status for v, (c, _, _) in controls.items()}
        finally:
            conductor.close()
            host.close()
    assert all(s["V1"] == "cruising" and s["V2"] == "fallback" for s in statuses.values()), statuses
    assert statuses[3]["V3"] == statuses[4]["V3"] == "cruising"  # V3 drives on after its failed step
    messages = [r.getMessage() for r in caplog.records]
    assert any(m.startswith("V2: policy failed at step 0") for m in messages)
    assert any(m.startswith("V3: failed to handle tick 2") for m in messages)


def test_a_host_whose_threads_disagree_with_its_nodes_is_refused_at_once(zenoh_settings, keys_dir):
    keys = Keys(zenoh_settings.region)
    settings = AgentSettings(vehicles=",".join(HOSTED), keys_dir=str(keys_dir), worker_threads=2,
                             zenoh_connect=zenoh_settings.zenoh_connect, region=zenoh_settings.region)
    identities = hosted_identities(settings)
    with bus.open_session(settings) as session:
        nodes = make_nodes(dict.fromkeys(HOSTED, session), keys, settings, identities)  # no threads of their own
        try:
            with pytest.raises(ValueError, match="groups=0"):
                AgentHost(session, keys, nodes, tick_identity=identities["V1"])
        finally:
            for node in nodes:
                node.close()


@pytest.mark.parametrize(("env", "setting"), [
    ({"AGENT_VEHICLES": "V1,V9"}, "AGENT_KEYS_DIR"),  # V9 has no key in the folder
    ({"AGENT_VEHICLES": "V1,V2", "AGENT_KEYS_DIR": "", "AGENT_KEY_FILE": "x.pem", "AGENT_CERT_FILE": "x.json"},
     "AGENT_KEY_FILE"),
    ({"AGENT_VEHICLES": "V1,V1"}, "AGENT_VEHICLES"),
    ({"AGENT_VEHICLES": "V1,V2", "AGENT_VEHICLE_ID": "V1"}, "AGENT_VEHICLES"),
])
def test_bad_hosting_settings_exit_2_naming_the_setting(zenoh_settings, keys_dir, env, setting):
    environ = _agent_env(zenoh_settings, AGENT_KEYS_DIR=str(keys_dir))
    environ.update(env)
    proc = subprocess.run([sys.executable, "-m", "vehicle_agent"], env=environ, capture_output=True, text=True,
                          timeout=60)
    assert proc.returncode == 2, proc.stderr
    assert f"bad setting {setting}" in proc.stderr and "Traceback" not in proc.stderr, proc.stderr
    if "V9" in env.get("AGENT_VEHICLES", ""):
        assert "no key or certificate for V9" in proc.stderr


def test_behind_a_router_with_access_control_each_hosted_vehicle_logs_in_as_itself(tmp_path, free_port):
    """The key set's router admits control/V2 only from the user V2: one process, one session per vehicle."""
    from mindcavs_proto.settings import ZenohSettings
    from mindcavs_proto.zenoh_access import ZENOH_ROUTER_CONFIG, password_file

    from mindcavs.keyset import issue_key_set, participants

    region = "test"
    folder = tmp_path / "keys"
    issue_key_set(folder, participants([(v, False) for v in HOSTED]), region=region)
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    router = subprocess.Popen([sys.executable, "-m", "mindcavs.router", "--listen", endpoint, "--config",
                               str(folder / ZENOH_ROUTER_CONFIG)], stdout=subprocess.DEVNULL, stderr=subprocess.STDOUT)
    log_path = tmp_path / "vehicle-agents.log"
    try:
        conductor_login = ZenohSettings(zenoh_connect=endpoint, region=region, zenoh_username="sim-conductor",
                                        zenoh_password_file=str(password_file(folder, "sim-conductor")))
        with log_path.open("wb") as log:
            proc = subprocess.Popen(
                [sys.executable, "-m", "vehicle_agent", "--vehicles", ",".join(HOSTED)],
                env=_agent_env(conductor_login, AGENT_KEYS_DIR=str(folder), AGENT_ZENOH_LOGIN_PER_VEHICLE="true"),
                stdout=log, stderr=subprocess.STDOUT,
            )
        try:
            deadline = time.monotonic() + 15
            while True:  # the router takes a moment to listen
                try:
                    session = bus.open_session(conductor_login)
                    break
                except Exception:
                    assert time.monotonic() < deadline, "the secured router never let the conductor in"
                    time.sleep(0.2)
            keys = Keys(region)
            with session:
                conductor = Conductor(session, keys, make_run("ia", scenario="S4"), _conductor(folder))
                try:
                    _wait_alive(session, keys, HOSTED, proc)
                    verifier = load_verifier(folder / "trust.json")
                    for step in range(3):
                        for vehicle_id, (_, payload, attachment) in conductor.step_controls(step, set(HOSTED)).items():
                            assert verify_attached(verifier, "control", payload, attachment, vehicle_id).ok
                finally:
                    conductor.close()
        finally:
            code = stop(proc)
        assert code == 0, log_path.read_text()
    finally:
        router.terminate()
        router.wait(timeout=10)
