"""Entry point: `vehicle-agent` / `python -m vehicle_agent` drives one vehicle, or several, until SIGTERM."""

from __future__ import annotations

import argparse
import contextlib
import logging
import signal
import sys
import threading

from mindcavs_proto import GoalPhraseError, Keys, bus, parse_goal_phrase
from mindcavs_proto.settings import load_settings

from .host import AgentHost, HostConfigError, hosted_identities, make_nodes, session_settings, worker_thread_count
from .settings import AgentSettings

log = logging.getLogger("vehicle_agent")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="vehicle-agent", description=__doc__)
    parser.add_argument("--vehicle-id", help="vehicle to drive (AGENT_VEHICLE_ID)")
    parser.add_argument("--vehicles", help="comma-separated vehicles this one process drives, each its own "
                        "participant (AGENT_VEHICLES; their keys from AGENT_KEYS_DIR)")
    parser.add_argument("--goal", help="goal phrase overriding the scenario's, for every vehicle driven (AGENT_GOAL)")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(levelname)s %(message)s")
    settings = load_settings(AgentSettings, "vehicle-agent", **vars(args))
    if settings.vehicles and "vehicle_id" in settings.model_fields_set:
        sys.stderr.write("vehicle-agent: bad setting AGENT_VEHICLES: set it or AGENT_VEHICLE_ID, not both\n")
        return 2
    if settings.goal:
        try:
            parse_goal_phrase(settings.goal)
        except GoalPhraseError as exc:
            sys.stderr.write(f"vehicle-agent: bad setting AGENT_GOAL: {exc}\n")
            return 2
    try:
        identities = hosted_identities(settings)
        logins = session_settings(settings)
    except HostConfigError as exc:
        sys.stderr.write(f"vehicle-agent: {exc}\n")
        return 2
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    keys = Keys(settings.region)
    vehicle_ids = settings.hosted_vehicle_ids
    with contextlib.ExitStack() as sessions_open:
        # every session is closed on the way out (an unclosed Zenoh session hangs the exit)
        try:
            if logins is None:
                session = sessions_open.enter_context(bus.open_session(settings))
                sessions = dict.fromkeys(vehicle_ids, session)
            else:
                sessions = {v: sessions_open.enter_context(bus.open_session(logins[v])) for v in vehicle_ids}
        except Exception as exc:  # zenoh raises its own ZError; the message is what the user needs
            sys.stderr.write(f"vehicle-agent: cannot open a Zenoh session (AGENT_ZENOH_CONNECT="
                             f"{settings.zenoh_connect}): {' '.join(str(exc).split())}\n")
            return 1
        nodes = make_nodes(sessions, keys, settings, identities)
        host = AgentHost(sessions[vehicle_ids[0]], keys, nodes, tick_identity=identities[vehicle_ids[0]],
                         groups=worker_thread_count(settings), reply_wait_s=settings.reply_wait_wall_s)
        if len(vehicle_ids) > 1:
            log.info("vehicle-agent drives %d vehicles in this process: %s", len(vehicle_ids), ", ".join(vehicle_ids))
        for vehicle_id in vehicle_ids:
            log.info("vehicle-agent %s ready", vehicle_id)
        stop.wait()
        host.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
