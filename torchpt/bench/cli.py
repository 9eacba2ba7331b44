"""The ``torchpt bench`` command: the time-against-error ladder of a config, and the
``render``, ``trace``, ``stress`` and ``mitsuba`` subcommands.

``add_parser(subparsers)`` registers ``bench`` on the main CLI's subparsers;
``run(args)`` executes it (:data:`USAGE` is what ``--help`` shows).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

from torchpt.errors import ConfigError, TorchptError

USAGE = """Time against error: render each scene of a bench config at a ladder of sample
counts per variant (integrator, sampler, compile, denoise ...), measure relMSE, PSNR
and SSIM against a converged reference, and write points.json/.csv, a summary.md
with the equal-time and equal-error read-offs, and one plot per scene (with
matplotlib). A config's optional stress: and mitsuba: sections run the numerical
stress figures and the Mitsuba 3 comparison after the ladder.

    torchpt bench --config configs/bench/cpu-smoke.yaml
    torchpt bench --config configs/bench/gpu-nee.yaml --scenes cornell \\
        --variants naive-compile nee-compile --baseline naive-compile

Subcommands (their options go after the subcommand's name):

    torchpt bench render --device cuda --resolution 512 --spp 16   throughput and stages
    torchpt bench trace --device cuda --paths 4194304 --compile    one batch, profiled
    torchpt bench stress --resolution 32 --spp 16                  numerical stress
    torchpt bench mitsuba --resolution 64 --spp 256                against Mitsuba 3
    torchpt bench denoise --device cuda --sizes 1920x1080          the denoiser's ms per call
    torchpt bench denoise-quality --spp 1 4 16                     its PSNR on Mitsuba renders, vs OIDN
    torchpt bench triton-compile --arch 90                         Triton compile seconds, no GPU needed
"""


def _resolution(text: str) -> tuple[int, int]:
    parts = text.lower().replace("x", " ").split()
    vals = tuple(int(p) for p in parts)
    return (vals[0], vals[0]) if len(vals) == 1 else (vals[0], vals[1])


def fill_bench_parser(p: argparse.ArgumentParser) -> argparse.ArgumentParser:
    p.add_argument("--config", help="a configs/bench/*.yaml file (the ladder; required without a subcommand)")
    p.add_argument("--out", help="output folder (default: the config's out, or bench_out/<name>)")
    p.add_argument("--device", help="override the config's device (cpu, cuda, auto)")
    p.add_argument("--scenes", nargs="+", help="run only these scenes (override the config's list)")
    p.add_argument("--variants", nargs="+", help="run only these variants (the baseline is always kept)")
    p.add_argument("--baseline", help="the variant the read-offs compare against (override the config's)")
    p.add_argument("--no-plots", action="store_true", help="skip the PNG plots")
    p.add_argument("--skip-ladder", action="store_true", help="only run the stress / mitsuba sections")
    p.add_argument("--skip-stress", action="store_true")
    p.add_argument("--skip-mitsuba", action="store_true", help="skip the mitsuba and versus sections")
    p.add_argument("--scene-dir", help="the folder of the versus section's scene files (default: the config's)")
    p.add_argument("--threads", type=int, default=None, help="torch CPU threads (torch.set_num_threads)")
    p.add_argument("--quiet", action="store_true")
    return p


def add_parser(subparsers: Any) -> argparse.ArgumentParser:
    """Register ``bench`` (and its subcommands) on an ``argparse`` subparsers object;
    returns its parser."""
    # No abbreviations: argparse would read a subcommand's --scene as an abbreviation of
    # this parser's --scenes or --scene-dir (ambiguous) before the subcommand sees it.
    p = subparsers.add_parser("bench", help="benchmarks: time against error (a config), render, trace, stress, mitsuba",
                              description=USAGE, formatter_class=argparse.RawDescriptionHelpFormatter,
                              allow_abbrev=False)
    fill_bench_parser(p)
    p.set_defaults(func=run, bench_command=None)
    sub = p.add_subparsers(dest="bench_command", metavar="SUBCOMMAND")
    _add_render(sub)
    _add_trace(sub)
    _add_stress(sub)
    _add_mitsuba(sub)
    _add_denoise(sub)
    _add_triton_compile(sub)
    return p


def _add_triton_compile(sub: Any) -> None:
    p = sub.add_parser("triton-compile", help="seconds to compile the render's Triton kernels, on the CPU",
                       description="Compile each Triton kernel a render needs for sm_ARCH on the CPU alone "
                                   "(no GPU: Triton's frontend, MLIR, LLVM and ptxas), into an empty cache; "
                                   "seconds per stage, registers, SASS size. Writes OUT/triton_compile.json.")
    p.add_argument("--arch", type=int, default=90, help="CUDA compute capability, e.g. 90 (H100, H200)")
    p.add_argument("--repeat", type=int, default=3, help="compiles per kernel (median)")
    p.add_argument("--out", default="bench_out/triton_compile")
    p.add_argument("--no-denoise", action="store_true", help="only the BVH kernel, not the denoiser's fused kernels")


def _add_render(sub: Any) -> None:
    from torchpt.bench.render import VARIANTS

    p = sub.add_parser("render", help="render throughput and time per stage, sorting and compaction on/off",
                       description="Render throughput and time per stage for each scene and variant (material "
                                   "sorting and compaction on/off). Prints a table; writes OUT/bench_render.json.")
    p.add_argument("--device", default="auto")
    p.add_argument("--resolution", type=int, default=128, help="square image side")
    p.add_argument("--spp", type=int, default=4)
    p.add_argument("--depth", type=int, default=8)
    p.add_argument("--scenes", nargs="+", default=None, help="builtin names or scene files "
                   "(default: cornell, cornell-spheres and ../shared's cornell_bunny.txt where present)")
    p.add_argument("--variants", nargs="+", default=None, choices=list(VARIANTS))
    p.add_argument("--integrator", default="nee")
    p.add_argument("--repeats", type=int, default=2, help="timed renders per variant (median)")
    p.add_argument("--compile", action="store_true", help="render with compile: true (the warm-up pays the compile)")
    p.add_argument("--threads", type=int, default=None, help="torch CPU threads")
    p.add_argument("--out", default="bench_out/render")


def _add_trace(sub: Any) -> None:
    p = sub.add_parser("trace", help="one batch under torch.profiler: host time, kernels, syncs",
                       description="Where one batch's time goes: wall time, summed kernel time, launches, "
                                   "synchronisations and the busiest operators of one traced batch. "
                                   "Writes OUT/trace_<integrator>[_compile].json.")
    p.add_argument("--device", default="auto")
    p.add_argument("--scene", default="cornell")
    p.add_argument("--integrator", default="nee")
    p.add_argument("--resolution", type=int, default=256)
    p.add_argument("--paths", type=int, default=65536, help="paths in the batch (pixels x samples)")
    p.add_argument("--depth", type=int, default=8)
    p.add_argument("--compile", action="store_true")
    p.add_argument("--stages", action="store_true", help="also time each stage of one more batch, synchronised")
    p.add_argument("--variants", nargs="+", default=["compact", "fixed", "graph"],
                   help="bounce loops measured: compact (sort and compaction), fixed (fixed shapes, no host "
                        "sync), graph (fixed, replayed as a CUDA graph; CUDA only)")
    p.add_argument("--top", type=int, default=25, help="operators listed")
    p.add_argument("--threads", type=int, default=None, help="torch CPU threads")
    p.add_argument("--out", default="bench_out/trace")


def _add_stress(sub: Any) -> None:
    p = sub.add_parser("stress", help="numerical stress: scale invariance, float32 vs float64, NaN/Inf counts",
                       description="Scale/translation invariance, float32 vs float64, NaN/Inf counts on grazing "
                                   "and degenerate scenes, denoiser fp16/bf16 vs fp32.")
    p.add_argument("--scene", default="cornell-spheres")
    p.add_argument("--resolution", type=int, default=32)
    p.add_argument("--spp", type=int, default=16)
    p.add_argument("--depth", type=int, default=None)
    p.add_argument("--device", default="cpu")
    p.add_argument("--threads", type=int, default=None, help="torch CPU threads")
    p.add_argument("--out", default="bench_out/stress")


def _add_mitsuba(sub: Any) -> None:
    p = sub.add_parser("mitsuba", help="converged images and speed against Mitsuba 3 (pip install torchpt[compare])",
                       description="torchpt against Mitsuba 3 (scalar_rgb): converged-image agreement and speed, "
                                   "same machine, same run. Writes OUT/compare_mitsuba.{json,md}, EXRs and PNGs.")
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


def _add_denoise(sub: Any) -> None:
    p = sub.add_parser("denoise", help="the denoiser's ms per call (feature forms and the learned model; fast "
                                       "path and reference)",
                       description="ms per call of torchpt.denoise.atrous on random inputs: both feature forms and "
                                   "the learned model, the device's fast path (fused Triton kernels on CUDA, the C "
                                   "level on the CPU) and the torch reference, and on CUDA the raw form as a CUDA "
                                   "graph. Writes OUT/denoise_speed.json.")
    p.add_argument("--device", default="cpu")
    p.add_argument("--sizes", nargs="+", type=_resolution, default=[(256, 256), (1920, 1080)], metavar="WxH")
    p.add_argument("--levels", type=int, default=5)
    p.add_argument("--repeat", type=int, default=5, help="timed calls per point (median)")
    p.add_argument("--threads", type=int, default=None, help="torch CPU threads")
    p.add_argument("--out", default="bench_out/denoise")
    from torchpt.bench.denoise_quality import DEFAULT_SCENES

    q = sub.add_parser("denoise-quality", help="the denoiser's PSNR on Mitsuba 3 renders at three scales, vs OIDN",
                       description="Raw / raw-phi defaults / defaults / OIDN HIGH on Mitsuba 3 renders of Cornell "
                                   "boxes (generated and cached outside the repository) and their scaled copies; "
                                   "sRGB PSNR after clamping to [0, 1]. Writes OUT/denoise_quality.json.")
    q.add_argument("--scenes", nargs="+", default=list(DEFAULT_SCENES), help="torchpt .txt scene files")
    q.add_argument("--spp", nargs="+", type=int, default=[1, 4, 16])
    q.add_argument("--ref-spp", type=int, default=1024)
    q.add_argument("--resolution", type=int, default=128, help="square image side")
    q.add_argument("--device", default="cpu", help="device of the torchpt filter")
    q.add_argument("--cache", default=None, help="data cache (default ~/.cache/torchpt/denoise-quality)")
    q.add_argument("--threads", type=int, default=None, help="torch CPU threads")
    q.add_argument("--timing-size", default="1920x1080",
                   help="WxH of the timing run (the first scene's data tiled), or 'none' to skip it")
    q.add_argument("--timing-repeat", type=int, default=3, help="calls per method in the timing run (median)")
    q.add_argument("--out", default="bench_out/denoise-quality")


def _run_triton_compile(args: argparse.Namespace) -> int:
    from torchpt.bench.triton_compile import run_triton_compile

    res = run_triton_compile(args.arch, args.repeat, Path(args.out), denoise=not args.no_denoise)
    print(res["markdown"])
    return 0


def _run_denoise(args: argparse.Namespace) -> int:
    from torchpt.bench.denoise_speed import run_denoise_speed

    device = _auto() if args.device == "auto" else args.device
    res = run_denoise_speed(list(args.sizes), args.levels, device, args.repeat, Path(args.out))
    print(res["markdown"])
    return 0


def _run_denoise_quality(args: argparse.Namespace) -> int:
    from torchpt.bench.denoise_quality import default_cache, run_denoise_quality

    device = _auto() if args.device == "auto" else args.device
    from torchpt.config import parse_resolution

    size = None if str(args.timing_size).lower() == "none" else parse_resolution(args.timing_size, "--timing-size")
    if args.timing_repeat < 1:
        from torchpt.errors import ConfigError

        raise ConfigError(f"--timing-repeat: must be at least 1, got {args.timing_repeat}")
    res = run_denoise_quality(list(args.scenes), args.resolution, tuple(args.spp), args.ref_spp,
                              Path(args.cache) if args.cache else default_cache(), device, Path(args.out),
                              timing_size=size, timing_repeat=args.timing_repeat)
    print(res["markdown"])
    return 0


def run(args: argparse.Namespace) -> int:
    """Run a benchmark config, or the subcommand ``args.bench_command``; returns the exit status.

    Raises:
        ConfigError: without a config or subcommand, or for a config's option given with a subcommand.
    """
    command = getattr(args, "bench_command", None)
    if getattr(args, "threads", None):
        import torch

        torch.set_num_threads(args.threads)
    if command is not None:
        if args.config:
            raise ConfigError(f"bench {command}: --config belongs to the ladder, not to {command}")
        return {"render": _run_render, "trace": _run_trace, "stress": _run_stress, "mitsuba": _run_mitsuba,
                "denoise": _run_denoise, "denoise-quality": _run_denoise_quality,
                "triton-compile": _run_triton_compile}[command](args)
    if not args.config:
        raise ConfigError("bench: give --config FILE (configs/bench/*.yaml) or a subcommand "
                          "(render, trace, stress, mitsuba, denoise, denoise-quality, triton-compile); "
                          "see torchpt bench --help")
    from torchpt.bench.error import load_bench_config, run_bench

    log = (lambda s: None) if getattr(args, "quiet", False) else (lambda s: print(s, flush=True))
    cfg = load_bench_config(args.config)
    if args.out:
        cfg.out = args.out
    if args.device:
        cfg.device = args.device
    if args.no_plots:
        cfg.plots = False
    if getattr(args, "scenes", None):
        cfg.scenes = list(args.scenes)
    if getattr(args, "baseline", None):
        if args.baseline not in cfg.variants:
            raise ConfigError(f"--baseline {args.baseline!r}: not a variant of {args.config}; "
                              f"it has {', '.join(cfg.variants)}")
        cfg.baseline = args.baseline
    if getattr(args, "variants", None):
        unknown = set(args.variants) - set(cfg.variants)
        if unknown:
            raise TorchptError(f"unknown variant(s) {sorted(unknown)}; the config has {list(cfg.variants)}")
        keep = set(args.variants) | {cfg.baseline}
        cfg.variants = {k: v for k, v in cfg.variants.items() if k in keep}
    out = cfg.out_dir
    if not args.skip_ladder and cfg.ladder:
        result = run_bench(cfg, log)
        log(f"wrote {', '.join(result['written'])}")
    if cfg.stress and not args.skip_stress:
        from torchpt.bench.stress import run_stress

        st = dict(cfg.stress)
        st.setdefault("device", cfg.device)
        res = run_stress(out_dir=out / "stress", log=log, **st)
        log(res["markdown"])
    for section in ("mitsuba", "versus"):
        mapping = getattr(cfg, section)
        if not mapping or args.skip_mitsuba:
            continue
        try:
            import mitsuba  # noqa: F401
        except ImportError:
            log(f"{section} section skipped: `pip install torchpt[compare]` (mitsuba) is not installed")
            continue
        mc = dict(mapping)
        mc.setdefault("device", cfg.device if cfg.device != "auto" else _auto())
        mc.setdefault("scenes", cfg.scenes)
        if section == "mitsuba":
            from torchpt.bench.compare import run_compare as run_section

            mc["resolution"] = _resolution(str(mc.get("resolution", 64))) if not isinstance(
                mc.get("resolution"), (list, tuple)) else tuple(mc["resolution"])
        else:
            from torchpt.bench.versus import run_versus as run_section

            if getattr(args, "scene_dir", None):
                mc["scene_dir"] = args.scene_dir
        res = run_section(out_dir=out / section, log=log, **mc)
        log(res["markdown"])
    return 0


def _auto() -> str:
    import torch

    return "cuda" if torch.cuda.is_available() else "cpu"


def _run_render(args: argparse.Namespace) -> int:
    from torchpt.bench.render import run_render_bench

    res = run_render_bench(args.scenes, args.device, args.resolution, args.spp, args.depth, args.variants,
                           args.integrator, args.repeats, args.compile, Path(args.out),
                           log=lambda s: print(s, flush=True))
    print("\n" + res["markdown"])
    m = res["meta"]
    print(f"\nwrote {Path(args.out) / 'bench_render.json'}  ({m.get('gpu', m['cpu'])}, {m['date']})")
    return 0


def _run_trace(args: argparse.Namespace) -> int:
    from torchpt.bench.trace import run_trace

    run_trace(args.scene, args.device, args.integrator, args.resolution, args.paths, args.depth, args.compile,
              args.stages, args.top, Path(args.out), log=lambda s: print(s, flush=True),
              variants=tuple(args.variants))
    return 0


def _run_stress(args: argparse.Namespace) -> int:
    from torchpt.bench.stress import run_stress

    res = run_stress(scene=args.scene, resolution=args.resolution, spp=args.spp, max_depth=args.depth,
                     device=args.device, out_dir=Path(args.out))
    print(res["markdown"])
    print(json.dumps({k: v for k, v in res.items() if k != "markdown"}, indent=1, default=str)[:4000])
    return 0


def _run_mitsuba(args: argparse.Namespace) -> int:
    try:
        import mitsuba  # noqa: F401
    except ImportError:
        raise ConfigError("torchpt bench mitsuba: mitsuba is not installed: pip install 'torchpt[compare]'") from None
    from torchpt.bench.compare import run_compare

    threads = args.mitsuba_threads or args.threads
    res = run_compare(args.scenes, args.resolution, args.spp, args.chunks, args.ref_spp, Path(args.out),
                      device=args.device, max_depth=args.depth, integrator=args.integrator,
                      mitsuba_threads=threads)
    print(res["markdown"])
    return 0
