"""``compile: true``: functions through ``torch.compile``, falling back to eager."""

from __future__ import annotations

import warnings

import torch


#: The ray queries ``compile: true`` may compile (see :func:`compiles_ray_query`).
RAY_QUERIES = ("spheres", "dense", "slab", "surfaces")


def compiles_ray_query(query: str, device: torch.device | str) -> bool:
    """Whether ``compile: true`` compiles ray query ``query`` (one of :data:`RAY_QUERIES`:
    the sphere test, the dense triangle test of small scenes, the torch BVH's slab test,
    the surface evaluation at hits)
    on ``device``. It does on GPUs. On CPUs it compiles the dense test (about half the
    time of the culled brute force it replaces) and the sphere test (its unrolled
    one-kernel form, 3–4× faster than eager; where a C compiler works the sphere tests
    run in C instead, faster still, and the compiled form is never called), not the BVH
    slab test (inductor's code is 1.5× slower there). A compiled surface evaluation is faster on its own (1.9×)
    but makes no render measurably faster and costs 1–4 s to compile. Shading compiles
    everywhere. (Measured alternatives table in docs/PERFORMANCE.md.)"""
    if query not in RAY_QUERIES:
        raise ValueError(f"unknown ray query {query!r}; known: {', '.join(RAY_QUERIES)}")
    return torch.device(device).type != "cpu" or query in ("dense", "spheres")


def compiled_or_eager(fn, what: str = "shading", dynamic: bool | None = True):
    """``fn`` through ``torch.compile``, built on the first call, or ``fn`` itself, with one
    warning naming ``what``, if compiling it fails. ``dynamic`` is torch.compile's (ray
    counts change every bounce; see ``TracerOptions.compile_dynamic``)."""
    state = {"fn": None}

    def call(*args):
        if state["fn"] is None:
            state["fn"] = torch.compile(fn, dynamic=dynamic)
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
