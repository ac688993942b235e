"""`python -m mindcavs.rerun_bridge`: run the Rerun bridge (see mindcavs.rerun_bridge.node)."""

import sys

from .node import main

sys.exit(main())
