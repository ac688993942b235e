"""`python -m rerun_bridge` / `rerun-bridge`: run the Rerun bridge until SIGTERM or SIGINT (see rerun_bridge.node)."""

from __future__ import annotations

import sys

from .node import main as run


def main() -> None:
    """Console-script entry point."""
    sys.exit(run(sys.argv[1:]))


if __name__ == "__main__":
    main()
