"""Agent host: the vehicles one process drives, each vehicle's signing identity, and the one tick subscription."""

from __future__ import annotations

import logging
import queue
import threading
import time
from collections.abc import Sequence
from pathlib import Path

import zenoh
from mindcavs_proto import Keys, Tick, bus
from mindcavs_proto.security import OPEN, Identity, SecurityError, identity_files, load_identity
from mindcavs_proto.zenoh_access import ZenohAccessError, password_file, read_password

from .node import AgentNode
from .settings import AgentSettings

log = logging.getLogger("vehicle_agent")


class HostConfigError(ValueError):
    """Settings that cannot drive these vehicles; `setting` is the variable to name in the exit message."""

    def __init__(self, setting: str, message: str) -> None:
        super().__init__(f"bad setting {setting}: {message}")
        self.setting = setting


def hosted_identities(settings: AgentSettings) -> dict[str, Identity]:
    """Each hosted vehicle's identity: its own signer, one verifier (the deployment's trust bundle) shared by all.

    Sharing the verifier is what one process should do anyway: it loads the bundle once, and the replay window of
    each signer (the conductor's ticks, the MEC's replies) is kept once per process.
    """
    vehicle_ids = settings.hosted_vehicle_ids
    if settings.keys_dir:
        if settings.key_file or settings.cert_file or settings.trust_bundle:
            raise HostConfigError("AGENT_KEYS_DIR", "set it or AGENT_KEY_FILE / AGENT_CERT_FILE / AGENT_TRUST_BUNDLE, "
                                  "not both")
        return _identities_from_folder(Path(settings.keys_dir), vehicle_ids)
    if len(vehicle_ids) > 1 and (settings.key_file or settings.cert_file):
        raise HostConfigError("AGENT_KEY_FILE", "it names one vehicle's key; a process driving several vehicles "
                              "takes each one's key from AGENT_KEYS_DIR (a `mindcavs keys init` folder)")
    try:
        identity = load_identity(settings.key_file, settings.cert_file, settings.trust_bundle)
    except SecurityError as exc:
        raise HostConfigError("AGENT_KEY_FILE / CERT_FILE / TRUST_BUNDLE", str(exc)) from None
    if identity.signer is not None and identity.signer.subject != vehicle_ids[0]:
        raise HostConfigError("AGENT_CERT_FILE", f"{settings.cert_file} is {identity.signer.subject!r}'s, not "
                              f"{vehicle_ids[0]!r}'s")
    return dict.fromkeys(vehicle_ids, identity)


def _identities_from_folder(folder: Path, vehicle_ids: Sequence[str]) -> dict[str, Identity]:
    shared = identity_files(folder, vehicle_ids[0])
    try:
        checker = load_identity("", "", str(shared.trust_bundle))
    except (SecurityError, OSError) as exc:
        raise HostConfigError("AGENT_KEYS_DIR", f"{folder}: {exc}") from None
    assert checker.verifier is not None
    identities = {}
    for vehicle_id in vehicle_ids:
        files = identity_files(folder, vehicle_id)
        if not (files.key_file.is_file() and files.cert_file.is_file()):
            raise HostConfigError("AGENT_KEYS_DIR", f"no key or certificate for {vehicle_id} in {folder} (make them "
                                  "with `mindcavs keys init`)")
        try:
            own = load_identity(str(files.key_file), str(files.cert_file), "")
        except (SecurityError, OSError) as exc:
            raise HostConfigError("AGENT_KEYS_DIR", f"{vehicle_id}: {exc}") from None
        assert own.signer is not None
        if own.signer.subject != vehicle_id:
            raise HostConfigError("AGENT_KEYS_DIR", f"{files.cert_file} is {own.signer.subject!r}'s, not "
                                  f"{vehicle_id!r}'s")
        if own.signer.certificate.issuer != checker.verifier.root_digest:
            raise HostConfigError("AGENT_KEYS_DIR", f"{files.cert_file} was not issued by the root of "
                                  f"{shared.trust_bundle}")
        identities[vehicle_id] = Identity(own.signer, checker.verifier)
    return identities


def session_settings(settings: AgentSettings) -> dict[str, AgentSettings] | None:
    """Each hosted vehicle's own Zenoh login (AGENT_ZENOH_LOGIN_PER_VEHICLE); None: one session for the process.

    A router with access control admits control/V3, V3's requests and V3's liveliness token only from the user V3,
    and one Zenoh session has one user: so each vehicle gets a session of its own, logged in as itself.
    """
    vehicle_ids = settings.hosted_vehicle_ids
    if not settings.zenoh_login_per_vehicle:
        if len(vehicle_ids) > 1 and settings.zenoh_username:
            raise HostConfigError("AGENT_ZENOH_USERNAME", "a login is one vehicle's; a process driving several "
                                  "vehicles logs each in as itself with AGENT_ZENOH_LOGIN_PER_VEHICLE=true")
        return None
    if not settings.keys_dir:
        raise HostConfigError("AGENT_ZENOH_LOGIN_PER_VEHICLE", "the passwords come from AGENT_KEYS_DIR, which is "
                              "not set")
    if settings.zenoh_username:
        raise HostConfigError("AGENT_ZENOH_LOGIN_PER_VEHICLE", "set it or AGENT_ZENOH_USERNAME, not both")
    logins = {}
    for vehicle_id in vehicle_ids:
        path = password_file(Path(settings.keys_dir), vehicle_id)
        try:
            read_password(path)
        except ZenohAccessError as exc:
            raise HostConfigError("AGENT_KEYS_DIR", f"no Zenoh login for {vehicle_id}: {exc}") from None
        logins[vehicle_id] = settings.model_copy(
            update={"zenoh_username": vehicle_id, "zenoh_password_file": str(path)})
    return logins


def worker_thread_count(settings: AgentSettings) -> int:
    """How many VehicleGroups run the hosted vehicles; 0: each node has its own worker thread."""
    hosted = len(settings.hosted_vehicle_ids)
    return 0 if hosted == 1 or settings.worker_threads == 0 else min(settings.worker_threads, hosted)


def make_nodes(sessions: dict[str, zenoh.Session], keys: Keys, settings: AgentSettings,
               identities: dict[str, Identity]) -> list[AgentNode]:
    """One AgentNode per hosted vehicle, on its session, with the process's settings and its own identity.

    With worker groups (worker_thread_count > 0) the nodes get no thread of their own: AgentHost runs them.
    """
    own_worker = worker_thread_count(settings) == 0
    nodes: list[AgentNode] = []
    try:
        for vehicle_id in settings.hosted_vehicle_ids:
            nodes.append(AgentNode(
                sessions[vehicle_id], keys, vehicle_id, goal_override=settings.goal, delta_max_s=settings.delta_max_s,
                reply_wait_wall_s=settings.reply_wait_wall_s, sensor_range_m=settings.sensor_range_m,
                retry_backoff_s=settings.retry_backoff_s, fcfs_retry_jitter_s=settings.fcfs_retry_jitter_s,
                # one import is enough: the module is shared by every node of the process
                preload_marl=settings.preload_marl and not nodes,
                perception_noise_x_m=settings.perception_noise_x_m,
                perception_noise_speed_mps=settings.perception_noise_speed_mps, identity=identities[vehicle_id],
                own_worker=own_worker,
            ))
    except Exception:
        for node in nodes:
            node.close()
        raise
    return nodes


class VehicleGroup:
    """One thread that runs the steps of several hosted vehicles, in a fixed order, tick after tick.

    A Python process runs one thread at a time, so a thread per vehicle buys no parallelism; what it costs is a
    wake-up and a GIL hand-over per vehicle and step. A group does one of each per tick. Every vehicle of a
    group waits for a due arbiter reply against the same deadline, `reply_wait_s` after the tick arrived (what
    a thread of its own would have given it), so the waits of a group never add up; a vehicle whose step fails
    is logged by id (AgentNode.handle) and its siblings go on.
    """

    def __init__(self, nodes: Sequence[AgentNode], reply_wait_s: float, name: str) -> None:
        self.nodes = tuple(nodes)
        self._reply_wait_s = reply_wait_s
        self._ticks: queue.Queue[Tick | None] = queue.Queue()
        self._thread = threading.Thread(target=self._work, name=name, daemon=True)
        self._thread.start()

    def deliver(self, tick: Tick) -> None:
        self._ticks.put(tick)

    def stop(self) -> None:
        self._ticks.put(None)

    def join(self, timeout_s: float) -> None:
        self._thread.join(timeout=timeout_s)

    def _work(self) -> None:
        while (tick := self._ticks.get()) is not None:
            deadline = time.monotonic() + self._reply_wait_s
            for node in self.nodes:
                node.handle(tick, reply_deadline=deadline)
        for node in self.nodes:
            node.finish()


class AgentHost:
    """The vehicles of one process on the wire.

    Every hosted vehicle stays its own participant: its own AgentNode (state, control publisher, requests signed
    with its own key) and its own liveliness token, so the conductor waits for and marks failed each vehicle as
    before. By default they also share the process's one Zenoh session; with per-vehicle logins
    (session_settings) each has its own. What they always share is the tick: one subscription, one decode and one
    signature check per tick for the whole process (with one process per vehicle, a fleet of n decoded every tick
    n times per step in total; hosting k vehicles per process divides that by k). The tick goes to each of
    `groups` VehicleGroups, or with `groups=0` to every node's own worker thread. A node catches its own failures
    per tick, so one vehicle's exception never stops its siblings.
    """

    def __init__(self, tick_session: zenoh.Session, keys: Keys, nodes: Sequence[AgentNode],
                 tick_identity: Identity = OPEN, *, groups: int = 0, reply_wait_s: float = 2.0) -> None:
        self.nodes = tuple(nodes)
        if any(n.has_own_worker == (groups > 0) for n in self.nodes):
            # make_nodes and this host must agree (both follow worker_thread_count), or steps would run twice
            # or never: say so now rather than from every tick's callback
            raise ValueError(f"groups={groups} but the nodes were made {'with' if groups else 'without'} "
                             "threads of their own (make_nodes and AgentHost both take worker_thread_count)")
        # vehicle i runs on group i mod groups: a vehicle always on the same thread, the groups about equal
        self.groups = tuple(
            VehicleGroup(self.nodes[g::groups], reply_wait_s, name=f"agents-{g}") for g in range(groups)
        )
        self._subscriber = bus.subscribe(tick_session, keys.tick(), Tick, self._dispatch, identity=tick_identity,
                                         kind="tick")
        # each token on the vehicle's own session: with per-vehicle logins, the router admits it only from there
        self._tokens = [bus.declare_liveliness(n.session, keys.alive("vehicle-agent", n.vehicle_id))
                        for n in self.nodes]

    def _dispatch(self, tick: Tick, _key: str) -> None:
        for group in self.groups:
            group.deliver(tick)
        if not self.groups:
            for node in self.nodes:
                node.deliver(tick)

    def close(self) -> None:
        """Stop listening, withdraw every token, then stop all workers together (not one 5 s join after another)."""
        self._subscriber.undeclare()
        for token in self._tokens:
            token.undeclare()
        for node in self.nodes:
            node.stop()
        for group in self.groups:
            group.stop()
        for group in self.groups:
            group.join(timeout_s=5)
        for node in self.nodes:
            node.close()
