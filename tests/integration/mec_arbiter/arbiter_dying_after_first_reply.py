"""`python -m mec_arbiter` with a crash point: the process dies (no shutdown path) just after its first reply left."""

from __future__ import annotations

import os
import sys
import time

from mec_arbiter import node

_reply = node.ArbiterNode._reply


def _reply_then_die(self, *args) -> None:
    _reply(self, *args)
    time.sleep(0.5)  # the reply reaches the vehicle before the process goes
    os._exit(137)


node.ArbiterNode._reply = _reply_then_die

if __name__ == "__main__":
    sys.exit(node.run(sys.argv[1:]))
