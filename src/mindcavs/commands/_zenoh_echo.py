"""A bare Zenoh queryable that answers every query with its own payload: the transport floor of `bench arbiter`.

`python -m mindcavs.commands._zenoh_echo ENDPOINT KEY` connects to the router at ENDPOINT, answers queries on
KEY until SIGTERM, and announces itself with a liveliness token on KEY + "/alive".
"""

from __future__ import annotations

import signal
import sys
import threading

from mindcavs_proto.bus import open_session
from mindcavs_proto.settings import ZenohSettings


def main(argv: list[str]) -> int:
    endpoint, key = argv
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    with open_session(ZenohSettings(zenoh_connect=endpoint, region="bench")) as session:

        def echo(query) -> None:
            payload = query.payload
            query.reply(query.key_expr, payload.to_bytes() if payload is not None else b"")

        queryable = session.declare_queryable(key, echo)
        token = session.liveliness().declare_token(f"{key}/alive")
        stop.wait()
        token.undeclare()
        queryable.undeclare()
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
