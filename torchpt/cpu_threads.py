"""CPU threading that shares the machine: OpenMP's wait policy and torch's thread count.

torch's CPU kernels run in OpenMP parallel regions, thousands per batch. Between two
regions GNU OpenMP's threads by default spin for a while before they sleep. On an idle
machine that saves a wake-up; beside another busy process it burns the core that
process needs, and the region's slowest thread sets the pace: on 2 cores with one
other busy process the built-in cornell rendered at 0.047 Msamples/s where half the
idle rate (0.11) would be fair. With ``OMP_WAIT_POLICY=PASSIVE`` waiting threads sleep
at once and leave the core to whoever needs it (``scripts/bench_shared_cpu.py`` prints
the figures; docs/PERFORMANCE.md has them).

OpenMP reads the policy once, when torch loads it, so it has to be in the environment
before ``import torch``. The ``torchpt`` command sets it first thing
(:func:`prefer_passive_waiting`); a program using the library sets it itself (in its
shell, or ``os.environ`` before importing torch) and may call :func:`use_available_cores`.
Nothing here imports torch at module level.
"""

from __future__ import annotations

import os
import sys

WAIT_POLICY = "OMP_WAIT_POLICY"


def prefer_passive_waiting(environ=None) -> bool:
    """Set ``OMP_WAIT_POLICY=PASSIVE`` in ``environ`` (default ``os.environ``) unless the
    user set a policy. True if the policy in force is passive: False if torch was already
    imported (OpenMP has read its policy then) or the user asked for another."""
    env = os.environ if environ is None else environ
    if "torch" in sys.modules and environ is None:
        return env.get(WAIT_POLICY, "").upper() == "PASSIVE"
    env.setdefault(WAIT_POLICY, "PASSIVE")
    return env[WAIT_POLICY].upper() == "PASSIVE"


def available_cores() -> int:
    """Cores this process may run on (its affinity mask, which container CPU sets and
    ``taskset`` narrow), at least 1."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):  # not Linux
        return max(1, os.cpu_count() or 1)


def use_available_cores() -> int:
    """torch's intra-op threads: ``OMP_NUM_THREADS`` if set (torch reads it itself), else
    one per available core (torch's own default counts the host's physical cores, which
    oversubscribes a process confined to fewer). Returns the thread count."""
    import torch

    if not os.environ.get("OMP_NUM_THREADS"):
        n = available_cores()
        if torch.get_num_threads() != n:
            torch.set_num_threads(n)
    return torch.get_num_threads()
