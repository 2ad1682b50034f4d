#!/usr/bin/env python3
"""Accuracy of every filter on the simulated experiments (the paper's Table 1) and the BROAD trials.

Same options as ``hmcs bench accuracy``; run ``python3 tools/bench_accuracy.py --help``. Writes
accuracy.md, results.json and the pictures to ``-o DIR`` (default out/accuracy); with ``--update-docs``
also docs/accuracy.md (between its measured-section markers) and docs/images/accuracy_*.png.
"""

from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from hmcs_daemon.cli.bench import accuracy_main  # noqa: E402

if __name__ == "__main__":
    sys.exit(accuracy_main())
