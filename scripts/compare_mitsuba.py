#!/usr/bin/env python
"""torchpt vs Mitsuba 3 (scalar_rgb): converged-image agreement and speed, same machine, same run.

    python scripts/compare_mitsuba.py --scenes cornell cornell-spheres --resolution 64 --spp 256 --chunks 8
    python scripts/compare_mitsuba.py --device cuda --resolution 256 --spp 1024 --chunks 16

Needs the optional extra ``pip install torchpt[compare]`` (mitsuba). Writes
``<out>/compare_mitsuba.{json,md}`` and per-scene EXRs and side-by-side PNGs.
"""

from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from torchpt.bench.cli import main_compare  # noqa: E402

if __name__ == "__main__":
    sys.exit(main_compare())
