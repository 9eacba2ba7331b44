"""Running the Triton kernels on the CPU: a snippet in a fresh process with Triton's
interpreter on (TRITON_INTERPRET=1 must be set before triton is first imported, so it
cannot be switched on inside the test process)."""

from __future__ import annotations

import importlib.util
import os
import subprocess
import sys

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

needs_triton = pytest.mark.skipif(importlib.util.find_spec("triton") is None, reason="triton not installed")


def run_interpreted(code: str, *args: str, timeout: int = 600) -> subprocess.CompletedProcess:
    """``python -c code args…`` with TRITON_INTERPRET=1 and this tree's torchpt first on the path."""
    env = dict(os.environ, TRITON_INTERPRET="1")
    env["PYTHONPATH"] = ROOT + os.pathsep + env.get("PYTHONPATH", "")
    return subprocess.run([sys.executable, "-c", code, *args], capture_output=True, text=True, env=env, timeout=timeout)
