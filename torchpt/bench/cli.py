"""The ``torchpt bench`` subcommand and the entry points of ``scripts/bench_*.py``.

``add_parser(subparsers)`` registers ``bench`` on the main CLI's subparsers;
``run(args)`` executes it (:data:`USAGE` is what ``--help`` shows).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

from torchpt.errors import TorchptError

USAGE = """Time against error: render each scene of a bench config at a ladder of sample
counts per variant (integrator, sampler, compile, denoise ...), measure relMSE, PSNR
and SSIM against a converged reference, and write points.json/.csv, a summary.md
with the equal-time and equal-error read-offs, and one plot per scene (with
matplotlib). A config's optional stress: and mitsuba: sections run the numerical
stress figures and the Mitsuba 3 comparison after the ladder.

    torchpt bench --config configs/bench/cpu-smoke.yaml
    torchpt bench --config configs/bench/gpu-full.yaml --out bench_out/gpu

The denoiser alone (no config):

    torchpt bench denoise [--device cuda] [--sizes 256x256 1920x1080] [--levels 5]
    torchpt bench denoise-quality [--spp 1 4 16] [--cache DIR]
"""


def _resolution(text: str) -> tuple[int, int]:
    parts = text.lower().replace("x", " ").split()
    vals = tuple(int(p) for p in parts)
    return (vals[0], vals[0]) if len(vals) == 1 else (vals[0], vals[1])


def _fill_bench(p: argparse.ArgumentParser) -> argparse.ArgumentParser:
    p.add_argument("what", nargs="?", choices=("denoise", "denoise-quality"),
                   help="denoise: ms per call of the denoiser; denoise-quality: its PSNR on another "
                        "renderer's images (see torchpt.bench.denoise_quality); neither: a --config run")
    p.add_argument("--config", help="a configs/bench/*.yaml file (required without WHAT)")
    p.add_argument("--out", help="output folder (default: the config's out, or bench_out/<name>)")
    p.add_argument("--device", help="override the config's device (cpu, cuda, auto)")
    p.add_argument("--scenes", nargs="+", help="run only these scenes (override the config's list)")
    p.add_argument("--variants", nargs="+", help="run only these variants (the baseline is always kept)")
    p.add_argument("--no-plots", action="store_true", help="skip the PNG plots")
    p.add_argument("--skip-ladder", action="store_true", help="only run the stress / mitsuba sections")
    p.add_argument("--skip-stress", action="store_true")
    p.add_argument("--skip-mitsuba", action="store_true")
    p.add_argument("--threads", type=int, default=None, help="torch CPU threads (torch.set_num_threads)")
    p.add_argument("--quiet", action="store_true")
    g = p.add_argument_group("denoise / denoise-quality")
    g.add_argument("--sizes", nargs="+", type=_resolution, default=None, metavar="WxH",
                   help="denoise: image sizes (default 256x256 1920x1080)")
    g.add_argument("--levels", type=int, default=5, help="denoise: levels (default 5)")
    g.add_argument("--repeat", type=int, default=5, help="denoise: timed calls per point (default 5)")
    g.add_argument("--spp", nargs="+", type=int, default=None, help="denoise-quality: noisy spp (default 1 4 16)")
    g.add_argument("--ref-spp", type=int, default=1024, help="denoise-quality: reference spp (default 1024)")
    g.add_argument("--resolution", type=int, default=128, help="denoise-quality: square size (default 128)")
    g.add_argument("--cache", help="denoise-quality: data cache (default ~/.cache/torchpt/denoise-quality)")
    return p


def add_parser(subparsers: Any) -> argparse.ArgumentParser:
    """Register ``bench`` on an ``argparse`` subparsers object; returns its parser."""
    p = subparsers.add_parser("bench", help="run time against error (spp ladder, reference, plots, summary)",
                              description=USAGE, formatter_class=argparse.RawDescriptionHelpFormatter)
    _fill_bench(p)
    p.set_defaults(func=run)
    return p


def run(args: argparse.Namespace) -> int:
    """Run a benchmark config; returns the exit status."""
    from torchpt.bench.error import load_bench_config, run_bench

    log = (lambda s: None) if getattr(args, "quiet", False) else (lambda s: print(s, flush=True))
    what = getattr(args, "what", None)
    if what is not None:
        return _run_denoise(args, what, log)
    if not args.config:
        raise TorchptError("torchpt bench: give --config FILE (or a WHAT: denoise, denoise-quality)")
    cfg = load_bench_config(args.config)
    if getattr(args, "threads", None):
        import torch

        torch.set_num_threads(args.threads)
    if args.out:
        cfg.out = args.out
    if args.device:
        cfg.device = args.device
    if args.no_plots:
        cfg.plots = False
    if getattr(args, "scenes", None):
        cfg.scenes = list(args.scenes)
    if getattr(args, "variants", None):
        unknown = set(args.variants) - set(cfg.variants)
        if unknown:
            raise TorchptError(f"unknown variant(s) {sorted(unknown)}; the config has {list(cfg.variants)}")
        keep = set(args.variants) | {cfg.baseline}
        cfg.variants = {k: v for k, v in cfg.variants.items() if k in keep}
    out = cfg.out_dir
    if not args.skip_ladder:
        result = run_bench(cfg, log)
        log(f"wrote {', '.join(result['written'])}")
    if cfg.stress and not args.skip_stress:
        from torchpt.bench.stress import run_stress

        st = dict(cfg.stress)
        st.setdefault("device", cfg.device)
        res = run_stress(out_dir=out / "stress", log=log, **st)
        log(res["markdown"])
    if cfg.mitsuba and not args.skip_mitsuba:
        try:
            import mitsuba  # noqa: F401
        except ImportError:
            log("mitsuba section skipped: `pip install torchpt[compare]` (mitsuba) is not installed")
        else:
            from torchpt.bench.compare import run_compare

            mc = dict(cfg.mitsuba)
            mc.setdefault("device", cfg.device if cfg.device != "auto" else _auto())
            mc.setdefault("scenes", cfg.scenes)
            mc["resolution"] = _resolution(str(mc.get("resolution", 64))) if not isinstance(
                mc.get("resolution"), (list, tuple)) else tuple(mc["resolution"])
            res = run_compare(out_dir=out / "mitsuba", log=log, **mc)
            log(res["markdown"])
    return 0


def _run_denoise(args: argparse.Namespace, what: str, log) -> int:
    import torch

    if getattr(args, "threads", None):
        torch.set_num_threads(args.threads)
    device = args.device or "cpu"
    if device == "auto":
        device = _auto()
    out = Path(args.out) if args.out else Path("bench_out") / what
    if what == "denoise":
        from torchpt.bench.denoise_speed import run_denoise_speed

        res = run_denoise_speed(args.sizes or [(256, 256), (1920, 1080)], args.levels, device, args.repeat, out, log)
    else:
        from torchpt.bench.denoise_quality import DEFAULT_SCENES, default_cache, run_denoise_quality

        res = run_denoise_quality(list(args.scenes or DEFAULT_SCENES), args.resolution, tuple(args.spp or (1, 4, 16)),
                                  args.ref_spp, Path(args.cache) if args.cache else default_cache(), device, out, log)
    log(res["markdown"])
    return 0


def _auto() -> str:
    import torch

    return "cuda" if torch.cuda.is_available() else "cpu"


def main(argv: list[str] | None = None) -> int:
    p = _fill_bench(argparse.ArgumentParser(prog="bench_error", description=USAGE,
                                            formatter_class=argparse.RawDescriptionHelpFormatter))
    args = p.parse_args(argv)
    try:
        return run(args)
    except TorchptError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2


def main_compare(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="compare_mitsuba", description="torchpt vs Mitsuba 3 (scalar_rgb)")
    p.add_argument("--scenes", nargs="+", default=["cornell", "cornell-spheres"])
    p.add_argument("--resolution", type=_resolution, default=(64, 64), metavar="WxH")
    p.add_argument("--spp", type=int, default=256, help="total spp per renderer (split into chunks)")
    p.add_argument("--chunks", type=int, default=8, help="independent renders per renderer (noise estimate)")
    p.add_argument("--ref-spp", type=int, default=4096, help="spp of the Mitsuba reference for relMSE")
    p.add_argument("--depth", type=int, default=None, help="max depth (default: the scene's)")
    p.add_argument("--integrator", default="nee")
    p.add_argument("--device", default="cpu")
    p.add_argument("--mitsuba-threads", type=int, default=None)
    p.add_argument("--threads", type=int, default=None,
                   help="CPU threads for both renderers (torch.set_num_threads and Mitsuba's pool)")
    p.add_argument("--out", default="bench_out/mitsuba")
    args = p.parse_args(argv)
    try:
        import mitsuba  # noqa: F401
    except ImportError:
        print("error: mitsuba is not installed: pip install 'torchpt[compare]'", file=sys.stderr)
        return 2
    from torchpt.bench.compare import run_compare

    if args.threads:
        import torch

        torch.set_num_threads(args.threads)
        args.mitsuba_threads = args.mitsuba_threads or args.threads
    res = run_compare(args.scenes, args.resolution, args.spp, args.chunks, args.ref_spp, Path(args.out),
                      device=args.device, max_depth=args.depth, integrator=args.integrator,
                      mitsuba_threads=args.mitsuba_threads)
    print(res["markdown"])
    return 0


def main_stress(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="bench_stress", description="numerical stress figures")
    p.add_argument("--scene", default="cornell-spheres")
    p.add_argument("--resolution", type=int, default=32)
    p.add_argument("--spp", type=int, default=16)
    p.add_argument("--depth", type=int, default=None)
    p.add_argument("--device", default="cpu")
    p.add_argument("--out", default="bench_out/stress")
    p.add_argument("--threads", type=int, default=None, help="torch CPU threads")
    args = p.parse_args(argv)
    if args.threads:
        import torch

        torch.set_num_threads(args.threads)
    from torchpt.bench.stress import run_stress

    res = run_stress(scene=args.scene, resolution=args.resolution, spp=args.spp, max_depth=args.depth,
                     device=args.device, out_dir=Path(args.out))
    print(res["markdown"])
    print(json.dumps({k: v for k, v in res.items() if k != "markdown"}, indent=1, default=str)[:4000])
    return 0
