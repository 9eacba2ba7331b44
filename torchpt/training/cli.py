"""``torchpt train-denoiser``: fit the denoiser's φ's to the tracer's own renders.

``add_parser(subparsers)`` registers the subcommand; ``run(args)`` executes it and
returns an exit code (130 when interrupted, after saving the checkpoint).
"""

from __future__ import annotations

import argparse
import shlex
import sys
from typing import Any

USAGE = """Learn the A-Trous denoiser's edge-stopping phi's from torchpt's own renders:
noisy low-spp renders (with their G-buffers) of the training scenes against a
converged reference, fitted with Adam on random crops; then scored on held-out
validation scenes. Writes to the config's out folder: denoise.yaml (the learned
settings, usable as `torchpt render --config denoise.yaml` or pasted into a render
config), metrics.json, comparison.png and checkpoint.pt.

    torchpt train-denoiser --config configs/train/denoiser.yaml
    torchpt train-denoiser --config configs/train/denoiser.yaml --set train.steps=400 --resume
"""


def add_parser(subparsers: Any) -> argparse.ArgumentParser:
    p = subparsers.add_parser("train-denoiser", help="learn the denoiser's phi's from the tracer's own renders",
                              description=USAGE, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--config", help="a configs/train/*.yaml file (default: the built-in defaults)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="override a config key, e.g. --set train.steps=400 (repeatable)")
    p.add_argument("--out", help="output folder (the config's out: key)")
    p.add_argument("--device", help="cpu, cuda, cuda:N or auto (the config's device: key)")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--resume", action="store_true", help="continue the checkpoint in the output folder")
    g.add_argument("--fresh", action="store_true", help="start over, replacing the output folder's checkpoint")
    p.set_defaults(func=run)
    return p


def run(args: argparse.Namespace) -> int:
    from torchpt.training.denoiser import load_train_config, score_table, train_denoiser

    overrides = list(args.set)
    if args.out is not None:
        overrides.append(f"out={args.out}")
    if args.device is not None:
        overrides.append(f"device={args.device}")
    cfg = load_train_config(args.config, overrides)
    try:
        result = train_denoiser(cfg, resume=args.resume, fresh=args.fresh,
                                log=lambda text: print(text, flush=True))
    except KeyboardInterrupt:  # before the training loop (rendering the data) or after it (scoring)
        print(f"torchpt: interrupted; the finished references stay cached in {cfg.cache_dir} and a checkpoint, "
              "once written, in the output folder: rerun with --resume to go on from them", file=sys.stderr)
        return 130
    print(score_table(result))
    print(f"torchpt: {result.step} steps, {result.seconds['data']:.1f} s rendering, "
          f"{result.seconds['train']:.1f} s training")
    for path in result.files:
        print(f"  {path}")
    if result.interrupted:
        again = ["torchpt", *(getattr(args, "argv", None) or ["train-denoiser"])]
        again = [a for a in again if a not in ("--fresh", "--resume")] + ["--resume"]
        print(f"torchpt: interrupted; continue with `{shlex.join(again)}`", file=sys.stderr)
        return 130
    return 0
