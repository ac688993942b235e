"""Entry point: `vehicle-agent` / `python -m vehicle_agent` drives one vehicle until SIGTERM."""

from __future__ import annotations

import argparse
import logging
import signal
import sys
import threading

from mindcavs_proto import GoalPhraseError, Keys, bus
from mindcavs_proto.security import SecurityError, load_identity
from mindcavs_proto.settings import load_settings

from .node import AgentNode
from .settings import AgentSettings

log = logging.getLogger("vehicle_agent")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="vehicle-agent", description=__doc__)
    parser.add_argument("--vehicle-id", help="vehicle to drive (AGENT_VEHICLE_ID)")
    parser.add_argument("--goal", help="goal phrase overriding the scenario's (AGENT_GOAL)")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(levelname)s %(message)s")
    settings = load_settings(AgentSettings, "vehicle-agent", **vars(args))
    try:
        identity = load_identity(settings.key_file, settings.cert_file, settings.trust_bundle)
    except SecurityError as exc:
        sys.stderr.write(f"vehicle-agent: bad setting AGENT_KEY_FILE / CERT_FILE / TRUST_BUNDLE: {exc}\n")
        return 2
    if identity.signer is not None and identity.signer.subject != settings.vehicle_id:
        sys.stderr.write(f"vehicle-agent: bad setting AGENT_CERT_FILE: {settings.cert_file} is "
                         f"{identity.signer.subject!r}'s, not {settings.vehicle_id!r}'s\n")
        return 2
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    keys = Keys(settings.region)
    with bus.open_session(settings) as session:
        try:
            node = AgentNode(
                session, keys, settings.vehicle_id, goal_override=settings.goal, delta_max_s=settings.delta_max_s,
                reply_wait_wall_s=settings.reply_wait_wall_s, sensor_range_m=settings.sensor_range_m,
                retry_backoff_s=settings.retry_backoff_s, fcfs_retry_jitter_s=settings.fcfs_retry_jitter_s,
                preload_marl=settings.preload_marl, perception_noise_x_m=settings.perception_noise_x_m,
                perception_noise_speed_mps=settings.perception_noise_speed_mps, identity=identity,
            )
        except GoalPhraseError as exc:
            sys.stderr.write(f"vehicle-agent: bad setting AGENT_GOAL: {exc}\n")
            return 2
        token = bus.declare_liveliness(session, keys.alive("vehicle-agent", settings.vehicle_id))
        log.info("vehicle-agent %s ready", settings.vehicle_id)
        stop.wait()
        token.undeclare()
        node.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
