"""``torchpt train-denoiser`` and ``torchpt fit-materials``: the training jobs' commands.

``add_parsers(subparsers)`` registers both; each ``run_*`` executes one and returns an
exit code (130 when interrupted, after saving what was reached).
"""

from __future__ import annotations

import argparse
import shlex
import sys
from typing import Any

TRAIN_USAGE = """Learn the A-Trous denoiser's edge-stopping phi's from torchpt's own renders:
noisy low-spp renders (with their G-buffers) of the training scenes against a
converged reference, fitted with Adam on random crops; then scored on held-out
validation scenes. Writes to the config's out folder: denoise.yaml (the learned
settings, usable as `torchpt render --config denoise.yaml` or pasted into a render
config), metrics.json, comparison.png and checkpoint.pt.

    torchpt train-denoiser --config configs/train/denoiser.yaml
    torchpt train-denoiser --config configs/train/denoiser.yaml --set train.steps=400 --resume
"""

FIT_USAGE = """Recover material parameters from an image by gradient descent through the path
tracer (inverse rendering): each step renders the scene with the current values at a
few spp, compares it with the target image and follows the gradient. The target is an
EXR, or the scene rendered with known values (then the error in the recovered values is
reported). Writes materials.yaml, metrics.json and comparison.png to the out folder.

    torchpt fit-materials --config configs/train/materials.yaml
    torchpt fit-materials --set target.image=photo.exr --set resolution=null
"""


def _job_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", help="a configs/train/*.yaml file (default: the built-in defaults)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="override a config key, e.g. --set fit.steps=100 (repeatable)")
    p.add_argument("--out", help="output folder (the config's out: key)")
    p.add_argument("--device", help="cpu, cuda, cuda:N or auto (the config's device: key)")


def _overrides(args: argparse.Namespace) -> list[str]:
    overrides = list(args.set)
    if args.out is not None:
        overrides.append(f"out={args.out}")
    if args.device is not None:
        overrides.append(f"device={args.device}")
    return overrides


def _print_files(files) -> None:
    for path in files:
        print(f"  {path}")


def _train_files(cfg) -> dict:
    """The reference caches and the checkpoint a train-denoiser job keeps, with their
    modification times: what an interrupted run finished is what changed."""
    files = [*sorted(cfg.cache_dir.glob("*.npz")), cfg.checkpoint_path]
    return {p: p.stat().st_mtime_ns for p in files if p.is_file()}


def add_parsers(subparsers: Any) -> None:
    p = subparsers.add_parser("train-denoiser", help="learn the denoiser's phi's from the tracer's own renders",
                              description=TRAIN_USAGE, formatter_class=argparse.RawDescriptionHelpFormatter)
    _job_options(p)
    g = p.add_mutually_exclusive_group()
    g.add_argument("--resume", action="store_true", help="continue the checkpoint in the output folder")
    g.add_argument("--fresh", action="store_true", help="start over, replacing the output folder's checkpoint")
    p = subparsers.add_parser("fit-materials", help="recover material parameters from an image (inverse rendering)",
                              description=FIT_USAGE, formatter_class=argparse.RawDescriptionHelpFormatter)
    _job_options(p)


def run_train_denoiser(args: argparse.Namespace) -> int:
    from torchpt.training.denoiser import load_train_config, score_table, train_denoiser

    cfg = load_train_config(args.config, _overrides(args))
    before = _train_files(cfg)
    try:
        result = train_denoiser(cfg, resume=args.resume, fresh=args.fresh,
                                log=lambda text: print(text, flush=True))
    except KeyboardInterrupt:  # before the training loop (rendering the data) or after it (scoring)
        after = _train_files(cfg)
        done = [str(p) for p, stamp in after.items() if before.get(p) != stamp]
        if not done:
            print("torchpt: interrupted before anything finished; nothing was written", file=sys.stderr)
        else:
            print(f"torchpt: interrupted; finished and kept: {', '.join(done)}; the same command goes on from "
                  "them (--resume continues a checkpoint)", file=sys.stderr)
        return 130
    if cfg.model == "learned":
        from torchpt.training.learned import score_table as learned_table

        print(learned_table(result))
    else:
        print(score_table(result))
    print(f"torchpt: {result.step} steps, {result.seconds['data']:.1f} s rendering, "
          f"{result.seconds['train']:.1f} s training")
    _print_files(result.files)
    if result.interrupted:
        again = ["torchpt", *(getattr(args, "argv", None) or ["train-denoiser"])]
        again = [a for a in again if a not in ("--fresh", "--resume")] + ["--resume"]
        print(f"torchpt: interrupted; continue with `{shlex.join(again)}`", file=sys.stderr)
        return 130
    return 0


def run_fit_materials(args: argparse.Namespace) -> int:
    from torchpt.training.materials import fit_materials, load_fit_config, summary

    cfg = load_fit_config(args.config, _overrides(args))
    try:
        result = fit_materials(cfg, log=lambda text: print(text, flush=True))
    except KeyboardInterrupt:  # while rendering the target or the previews
        print("torchpt: interrupted before the fit's outputs were written", file=sys.stderr)
        return 130
    print(summary(result))
    print(f"torchpt: {result.step} steps in {result.seconds:.1f} s")
    _print_files(result.files)
    return 130 if result.interrupted else 0
