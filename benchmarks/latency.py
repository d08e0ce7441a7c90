"""Per-step latency of the calibrators; ``onlinecal bench`` runs the same.

    python -m benchmarks.latency [--frames 500] [--runs 3] [--long] [--batch-sizes 100,1000]

See :mod:`onlinecal_sim.latency` for what is measured and how.
"""

import sys

from onlinecal_sim.latency import main

if __name__ == "__main__":
    sys.exit(main())
