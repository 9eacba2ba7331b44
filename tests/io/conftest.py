from __future__ import annotations

from pathlib import Path

import pytest

# test modules define DATA themselves (tests/ is not a package)
SHARED = Path(__file__).resolve().parents[2].parent / "shared"


@pytest.fixture
def shared() -> Path:
    if not (SHARED / "scenes").is_dir():
        pytest.skip(f"shared scenes not found at {SHARED}")
    return SHARED
