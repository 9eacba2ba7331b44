#!/usr/bin/env python
"""Numerical stress: scale/translation invariance, float32 vs float64, NaN/Inf counts on
grazing and degenerate scenes, denoiser fp16/bf16 vs fp32.

    python scripts/bench_stress.py --device cpu --resolution 32 --spp 16
    python scripts/bench_stress.py --device cuda --resolution 256 --spp 256
"""

from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from torchpt.bench.cli import main_stress  # noqa: E402

if __name__ == "__main__":
    sys.exit(main_stress())
