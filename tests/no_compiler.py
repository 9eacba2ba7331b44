"""Run Python code in a fresh process that finds no C compiler and an empty kernel cache
(for the tests that each C fast path gives way to its torch reference)."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path


def run_python(code: str, cache: Path, compiler: bool = False) -> tuple[list[str], str]:
    """``python -c code`` with its kernel cache in ``cache`` and, unless ``compiler``, no
    cc/gcc/clang on PATH: (stdout lines, stderr). Fails the caller if it exits non-zero."""
    env = {**os.environ, "XDG_CACHE_HOME": str(cache)}
    if not compiler:
        env.update(PATH=str(cache), CC="")
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    return out.stdout.splitlines(), out.stderr
