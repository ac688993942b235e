"""`python -m mec_arbiter` / `mec-arbiter`: run the MEC arbiter service until SIGTERM or SIGINT."""

from __future__ import annotations

import sys

from .node import run


def main() -> None:
    """Console-script entry point."""
    sys.exit(run(sys.argv[1:]))


if __name__ == "__main__":
    main()
