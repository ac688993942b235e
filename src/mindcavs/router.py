"""A Zenoh router process (zenoh-python in router mode), as the launcher's local stand-in for zenohd."""

from __future__ import annotations

import argparse
import logging
import signal
import sys
import threading

from mindcavs_proto.bus import open_session
from mindcavs_proto.settings import ZenohSettings


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="mindcavs-router", description=__doc__)
    parser.add_argument("--listen", default="tcp/127.0.0.1:7447", help="endpoint(s) to listen on, comma-separated")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s router %(levelname)s %(message)s")
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    try:
        session = open_session(ZenohSettings(zenoh_mode="router", zenoh_listen=args.listen))
    except Exception as exc:  # zenoh raises ZError for a taken port; say it in one line
        sys.stderr.write(f"router: cannot listen on {args.listen}: {exc}\n")
        return 1
    with session:
        logging.info("router listening on %s", args.listen)
        stop.wait()
    return 0


if __name__ == "__main__":
    sys.exit(main())
