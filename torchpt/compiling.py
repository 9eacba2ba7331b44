"""``compile: true``: functions through ``torch.compile``, falling back to eager."""

from __future__ import annotations

import warnings


def compiled_or_eager(fn, what: str = "shading"):
    """``fn`` through ``torch.compile`` (dynamic shapes: ray counts change every bounce),
    built on the first call, or ``fn`` itself, with one warning naming ``what``, if
    compiling it fails."""
    state = {"fn": None}

    def call(*args):
        import torch

        if state["fn"] is None:
            state["fn"] = torch.compile(fn, dynamic=True)
        try:
            return state["fn"](*args)
        except Exception as e:  # noqa: BLE001 - compile errors surface on the first call
            if state["fn"] is fn:
                raise
            warnings.warn(f"torchpt: compile: true failed ({type(e).__name__}: {str(e).splitlines()[0][:200]}); "
                          f"{what} runs eagerly", stacklevel=2)
            state["fn"] = fn
            return fn(*args)

    return call
