#!/usr/bin/env python
"""Run time against error: ``python scripts/bench_error.py --config configs/bench/cpu-smoke.yaml``.

The same as ``torchpt bench --config ...``; see ``torchpt/bench/error.py``.
"""

from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from torchpt.bench.cli import main  # noqa: E402

if __name__ == "__main__":
    sys.exit(main())
