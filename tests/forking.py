"""Run a function in a forked child and get its result back (for the tests that a thread
pool started in the parent does not hang its forked children)."""

from __future__ import annotations

import multiprocessing


def in_forked_child(fn, timeout: float = 60.0):
    """``fn()`` in a child forked from this process; its (picklable) result. A child that
    hangs fails the caller after ``timeout`` seconds (``queue.Empty``) and is killed."""
    ctx = multiprocessing.get_context("fork")
    queue = ctx.Queue()
    proc = ctx.Process(target=lambda: queue.put(fn()))
    proc.start()
    try:
        return queue.get(timeout=timeout)
    finally:
        proc.join(10)
        if proc.is_alive():
            proc.kill()
