"""A Zenoh router process (zenoh-python in router mode), as the launcher's local stand-in for zenohd."""

from __future__ import annotations

import argparse
import json
import logging
import signal
import sys
import threading

import zenoh
from mindcavs_proto.bus import zenoh_config
from mindcavs_proto.settings import ZenohSettings

DEFAULT_LISTEN = "tcp/127.0.0.1:7447"


def _endpoints(text: str) -> str:
    return json.dumps([e.strip() for e in text.split(",") if e.strip()])


def _router_config(config_file: str, listen: str | None, connect: str | None = None) -> zenoh.Config:
    """The given router config (users, access control), forced to router mode; `listen` replaces its endpoints,
    `connect` sets the routers it links to."""
    conf = zenoh.Config.from_file(config_file)
    conf.insert_json5("mode", '"router"')
    if listen:
        conf.insert_json5("listen/endpoints", _endpoints(listen))
    if connect:
        conf.insert_json5("connect/endpoints", _endpoints(connect))
    return conf


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="mindcavs-router", description=__doc__)
    parser.add_argument("--listen", default=None,
                        help=f"endpoint(s) to listen on, comma-separated (default {DEFAULT_LISTEN}, or the config's)")
    parser.add_argument("--connect", default=None,
                        help="other routers to link to, comma-separated (a region's router joined to the road's)")
    parser.add_argument("--config", default=None, metavar="FILE",
                        help="Zenoh router config, e.g. the zenoh-router.json5 of `mindcavs keys init` (users and "
                             "access control); without it the router lets everyone in")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s router %(levelname)s %(message)s")
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    if args.config:
        try:
            conf = _router_config(args.config, args.listen, args.connect)
        except Exception as exc:  # zenoh raises ZError for a missing file or a bad config
            sys.stderr.write(f"router: bad --config {args.config}: {exc}\n")
            return 2
        opener = lambda: zenoh.open(conf)  # noqa: E731
    else:
        conf = zenoh_config(ZenohSettings(zenoh_mode="router", zenoh_listen=args.listen or DEFAULT_LISTEN))
        if args.connect:
            conf.insert_json5("connect/endpoints", _endpoints(args.connect))
        opener = lambda: zenoh.open(conf)  # noqa: E731
    where = args.listen or ("the config's endpoints" if args.config else DEFAULT_LISTEN)
    try:
        session = opener()
    except Exception as exc:  # zenoh raises ZError for a taken port or an unreadable users file; say it in one line
        sys.stderr.write(f"router: cannot start listening on {where}: {exc}\n")
        return 1
    with session:
        logging.info("router listening on %s%s%s", where, f" with {args.config}" if args.config else " (open)",
                     f", linked to {args.connect}" if args.connect else "")
        stop.wait()
    return 0


if __name__ == "__main__":
    sys.exit(main())
