"""Entry point: `sim-conductor` / `python -m sim_conductor` runs the configured experiment and exits."""

from __future__ import annotations

import argparse
import logging
import signal
import sys
import threading

from mindcavs_proto import Keys, ScenarioError, bus, load_scenario
from mindcavs_proto.security import Role, SecurityError, load_identity
from mindcavs_proto.settings import load_settings

from .domain.faults import parse_faults
from .node import Conductor, ConductorError
from .settings import BUILT_MODES, ConductorSettings

log = logging.getLogger("sim_conductor")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="sim-conductor", description=__doc__)
    parser.add_argument("--scenario", help="S1, S2, S3 or a scenario TOML path (CONDUCTOR_SCENARIO)")
    parser.add_argument("--mode", help="ia, fcfs, marl or mind (CONDUCTOR_MODE)")
    parser.add_argument("--runs", type=int, help="number of runs (CONDUCTOR_RUNS)")
    parser.add_argument("--seed", type=int, help="seed of the first run (CONDUCTOR_SEED)")
    parser.add_argument("--out", dest="out_dir", help="output folder (CONDUCTOR_OUT_DIR)")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(levelname)s %(message)s")
    settings = load_settings(ConductorSettings, "sim-conductor", **vars(args))
    if settings.mode not in BUILT_MODES:
        sys.stderr.write(f"sim-conductor: mode {settings.mode!r} is not built yet (built: {', '.join(BUILT_MODES)})\n")
        return 2
    try:
        scenario = load_scenario(settings.scenario)
    except ScenarioError as exc:
        sys.stderr.write(f"sim-conductor: bad setting CONDUCTOR_SCENARIO: {exc}\n")
        return 2

    try:
        identity = load_identity(settings.key_file, settings.cert_file, settings.trust_bundle)
    except SecurityError as exc:
        sys.stderr.write(f"sim-conductor: bad setting CONDUCTOR_KEY_FILE / CERT_FILE / TRUST_BUNDLE: {exc}\n")
        return 2
    if identity.signer is not None and identity.signer.certificate.role is not Role.CONDUCTOR:
        sys.stderr.write(f"sim-conductor: bad setting CONDUCTOR_CERT_FILE: {settings.cert_file} is not a conductor's "
                         "certificate\n")
        return 2

    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    keys = Keys(settings.region)
    try:
        session = bus.open_session(settings)
    except Exception as exc:  # zenoh raises its own ZError; the message is what the user needs
        sys.stderr.write(f"sim-conductor: cannot open a Zenoh session (CONDUCTOR_ZENOH_CONNECT="
                         f"{settings.zenoh_connect}): {' '.join(str(exc).split())}\n")
        return 1
    with session:
        conductor = Conductor(
            session, keys, control_timeout_s=settings.control_timeout_s, start_timeout_s=settings.start_timeout_s,
            status_timeout_s=settings.status_timeout_s, stop=stop,
            batch_notice_timeout_s=settings.batch_notice_timeout_s,
            hold_on_arbiter_loss=settings.hold_on_arbiter_loss, arbiter_hold_timeout_s=settings.arbiter_hold_timeout_s,
            faults=parse_faults(settings.fault), identity=identity,
        )
        token = bus.declare_liveliness(session, keys.alive("sim-conductor", "main"))
        try:
            conductor.run_experiment(
                scenario, settings.mode, settings.seed, settings.runs, settings.out_dir, resume=settings.resume
            )
        except ConductorError as exc:
            log.error("%s", exc)
            return 1
        finally:
            token.undeclare()
            conductor.close()
    log.info("results written to %s", settings.out_dir / "results.json")
    return 0


if __name__ == "__main__":
    sys.exit(main())
