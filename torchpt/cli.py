"""The ``torchpt`` command: ``render``, ``denoise``, ``bench``, ``train-denoiser``, ``fit-materials``, ``view``, ``scenes``.

Errors a user can cause (bad scene, bad option, missing file) print one line and
exit with status 2; they never show a traceback.
"""

from __future__ import annotations

import argparse
import shlex
import sys
import time
import warnings
from pathlib import Path

from torchpt.errors import TorchptError


def _resolution(text: str) -> tuple[int, int]:
    try:
        w, h = text.lower().split("x")
        w, h = int(w), int(h)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected WxH, e.g. 640x480, got {text!r}") from None
    if w < 1 or h < 1:
        raise argparse.ArgumentTypeError(f"resolution must be positive, got {text!r}")
    return w, h


def positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a whole number, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1, got {value}")
    return value


def add_render_parser(sub) -> None:
    from torchpt.config import INTEGRATORS, SAMPLERS
    from torchpt.options import ACCELERATORS

    p = sub.add_parser(
        "render", help="render a scene (default: the built-in Cornell box)",
        description="Render a scene with the wavefront path tracer and write <out>/<name>.exr/.png plus the "
                    "first-hit G-buffer (albedo, normal, position, depth, material) as EXR and PNG views.")
    p.add_argument("scene", nargs="?", default=None,
                   help="built-in scene name (cornell, cornell-spheres) or a .txt/.yaml scene file "
                        "(default: cornell, or the config's scene)")
    p.add_argument("--spp", type=positive_int, help="samples per pixel (default: the scene's ITERATIONS / render.spp)")
    p.add_argument("--out", help="output folder (default: ./out)")
    p.add_argument("--name", help="output base name (default: the scene's FILE or name)")
    p.add_argument("--device", help="cpu, cuda, cuda:N or auto (default: auto = cuda if available)")
    p.add_argument("--seed", type=int, help="random seed; the same seed gives the same image on the same device")
    p.add_argument("--resolution", type=_resolution, metavar="WxH", help="override the scene's resolution")
    p.add_argument("--depth", type=positive_int, help="maximum ray segments per path (default: the scene's DEPTH)")
    p.add_argument("--integrator", choices=list(INTEGRATORS),
                   help="nee: light sampling with MIS (default); naive: light only when a path hits it")
    p.add_argument("--sampler", choices=list(SAMPLERS),
                   help="sobol: stratified camera and first-vertex samples (default); independent: all hashed")
    p.add_argument("--accel", choices=list(ACCELERATORS),
                   help="ray-query accelerator (default: auto; see docs/accel.md)")
    p.add_argument("--compile", action="store_true",
                   help="torch.compile the per-ray shading into fused kernels (the first batch pays the compile)")
    p.add_argument("--config", help="a render config YAML (configs/render/*.yaml); options given here override it")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="override any config key, e.g. --set render.compact=false (repeatable)")
    p.add_argument("--tonemap", choices=["clamp", "reinhard", "aces"], help="PNG tone mapping (default: clamp)")
    p.add_argument("--exposure", type=float, help="PNG exposure in stops (default: 0)")
    p.add_argument("--denoise", action="store_true", help="also write <name>.denoised.exr/.png (A-Trous, G-buffer guided)")
    p.add_argument("--no-aovs", action="store_true", help="do not write the G-buffer images nor the variance")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--distributed", action="store_true",
                   help="split the samples over the processes of a torchrun job "
                        "(torchrun --nproc_per_node N -m torchpt render --distributed ...); rank 0 writes")
    p.add_argument("--dist-timeout", type=float, default=300.0, metavar="S",
                   help="seconds a collective may wait for the other ranks before the job fails (default 300)")


def build_config(args):
    from torchpt.config import RenderConfig, apply_override, load_render_config

    cfg = load_render_config(args.config) if args.config else RenderConfig()
    r, o = cfg.render, cfg.output
    # Each option given on the command line replaces its config value: (flag, target, field).
    for flag, target, key in (("scene", cfg, "scene"), ("device", cfg, "device"), ("resolution", cfg, "resolution"),
                              ("spp", r, "spp"), ("seed", r, "seed"), ("depth", r, "max_depth"),
                              ("integrator", r, "integrator"), ("sampler", r, "sampler"), ("accel", r, "accel"),
                              ("out", o, "out"), ("name", o, "name"), ("tonemap", o, "tonemap"),
                              ("exposure", o, "exposure")):
        if getattr(args, flag) is not None:  # no default: a misspelt flag here fails loudly
            setattr(target, key, getattr(args, flag))
    if args.compile:
        r.compile = True
    if args.no_aovs:
        o.aovs = False
    if args.denoise and cfg.denoise is None:
        cfg.denoise = {}
    for assignment in args.set:
        apply_override(cfg, assignment)
    r.validate()
    # Everything that is checked when the files are written is checked now too, so that
    # a bad option fails before the render rather than after it.
    from torchpt.api import check_output_name, resolve_device
    from torchpt.tonemap import check_tonemap

    try:
        check_tonemap(o.tonemap, o.exposure)
    except TorchptError as e:
        raise TorchptError(f"output.tonemap / output.exposure{_from_config(args)}: {e}") from None
    if o.name is not None:
        check_output_name(o.name)
    if not getattr(args, "distributed", False):  # there, each rank resolves its own device
        resolve_device(cfg.device)
    if cfg.denoise is not None:  # fail before rendering, not after
        from torchpt.api import denoise_settings

        denoise_settings(cfg.denoise)
    return cfg


def _from_config(args) -> str:
    return f" (in {args.config} or the command line)" if getattr(args, "config", None) else ""


def cmd_render(args) -> int:
    import torchpt
    from torchpt.api import resolve_device
    from torchpt.io.images import prepare_output_folder

    cfg = build_config(args)
    if not 0 < args.dist_timeout < float("inf"):
        raise TorchptError(f"--dist-timeout must be a positive number of seconds, got {args.dist_timeout:g}")
    shard = None
    if getattr(args, "distributed", False):
        from torchpt.distributed import init_from_env

        shard, device = init_from_env(cfg.device, timeout_s=args.dist_timeout)
        if not shard.is_main:
            args.no_progress = True
    if shard is None or shard.is_main:
        prepare_output_folder(cfg.output.out, "output folder (--out)", keep=False)  # save() makes it
    try:
        scene = torchpt.load_scene(cfg.scene, limits=cfg.render.limits)
    except TorchptError as e:
        if getattr(e, "path", None) is None and args.config:  # a bad name: say where it came from
            raise TorchptError(f"scene{_from_config(args)}: {e}") from None
        raise
    if cfg.resolution is not None:
        scene.camera.width, scene.camera.height = cfg.resolution
    if shard is None:
        device = resolve_device(cfg.device)
    try:
        return _render_and_save(args, cfg, scene, device, shard)
    finally:
        if shard is not None:
            import torch.distributed as dist

            if dist.is_initialized():
                dist.destroy_process_group()


def _render_and_save(args, cfg, scene, device, shard) -> int:
    import torch
    from tqdm import tqdm

    import torchpt

    from torchpt.api import check_film_fits, check_output_name

    quiet = shard is not None and not shard.is_main
    if device.type == "cpu":
        from torchpt.cpu_threads import use_available_cores

        use_available_cores()
    # A .txt FILE line may hold a folder part, as torchpt.save allows; the files go into
    # --out under its last part. Checked now, so that a bad name cannot waste the render.
    name = check_output_name(cfg.output.name or Path(str(scene.name)).name or "render")
    spp = int(cfg.render.spp or scene.spp)
    W, H = scene.camera.width, scene.camera.height
    check_film_fits(W, H, device, cfg.render.tracing_dtype(scene.materials.base_color.dtype))
    ranks = "" if shard is None else f" x {shard.world_size} ranks"
    if not quiet:
        print(f"torchpt: rendering {scene.name} ({scene.source or 'built-in'}) at {W}x{H}, {spp} spp, "
              f"depth {cfg.render.max_depth or scene.max_depth}, on {device}{ranks}")
    bar = None if args.no_progress else tqdm(total=spp, unit="spp", desc="render", dynamic_ncols=True,
                                              file=sys.stderr)

    argv = getattr(args, "argv", None) or ["render", str(cfg.scene)]
    first_batch = [True]

    def progress(done: int, total: int) -> None:
        seconds = time.perf_counter() - t0
        if bar is not None:
            bar.update(done - bar.n)
            bar.set_postfix_str(f"{done * W * H / max(seconds, 1e-9) / 1e6:.2f} Msamples/s")
        if first_batch[0] and done > 0 and not quiet:
            # The first batch gives the rate; a long render is said so once, and goes on.
            first_batch[0] = False
            line = long_render_line(seconds * total / done, spp, W, H, device, argv)
            if line:
                (bar.write if bar is not None else print)(line, file=sys.stderr)

    warming = None
    if cfg.denoise is not None and not quiet:
        from torchpt.api import denoise_settings
        from torchpt.denoise.image import warm_denoiser

        # On a GPU the denoiser's kernels compile (seconds, the first time) while the render runs.
        warming = warm_denoiser(W, H, device, denoise_settings(cfg.denoise))
    t0 = time.perf_counter()
    try:
        result = torchpt.render(scene, device=device, settings=cfg.render, progress=progress)
    except RuntimeError as e:
        if shard is None:
            raise
        raise TorchptError(f"rank {shard.rank}/{shard.world_size}: the distributed render failed "
                           f"(another rank died or timed out?): {str(e).splitlines()[0]}") from None
    if bar is not None:
        bar.close()
    if quiet:
        return 0
    if result.interrupted:
        print(f"torchpt: interrupted; saving the {result.spp} spp accumulated so far", file=sys.stderr)
    if result.spp == 0:
        print("torchpt: no sample finished; nothing written", file=sys.stderr)
        return 130
    try:
        written = torchpt.save(result, cfg.output.out, name, tonemap=cfg.output.tonemap,
                               exposure=cfg.output.exposure, aovs=cfg.output.aovs)
        if cfg.denoise is not None:
            from torchpt.api import denoise_result

            if warming is not None:
                warming.join()

            written += denoise_result(result, cfg.output.out, name, cfg.denoise, tonemap=cfg.output.tonemap,
                                      exposure=cfg.output.exposure)
    except KeyboardInterrupt:
        print(f"torchpt: interrupted while writing the images to {cfg.output.out}; each file there is "
              "complete (writes are atomic), but some may be missing", file=sys.stderr)
        return 130
    wall = time.perf_counter() - t0
    print("torchpt: wrote")
    for path in written:
        print(f"  {path}")
    rate = result.spp * W * H / max(result.time_seconds, 1e-9)
    print(f"torchpt: {result.spp} spp in {result.time_seconds:.2f} s render, {wall:.2f} s wall "
          f"({rate / 1e6:.3f} Msamples/s)")
    warmup = result.stage_seconds.get("warmup", 0.0)
    if warmup > 1.0:
        steady = result.spp * W * H / max(result.stage_seconds["steady"], 1e-9)
        print(f"torchpt: of which {warmup:.2f} s first-batch warm-up (kernel compiles, first allocations; "
              f"cached for later renders); steady state {steady / 1e6:.3f} Msamples/s")
    if not result.interrupted:
        more = {"--spp": str(spp * 8), "--resolution": f"{W * 2}x{H * 2}"}
        longer = _duration(result.stage_seconds.get("steady", result.time_seconds) * 32)  # warm-up paid once
        cost = f"32x the samples: about {longer} on {device}"
        if device.type != "cuda" and torch.cuda.is_available():
            more["--device"] = "cuda"
            cost += ", less on the GPU"
        print(f"torchpt: for a cleaner image ask for more samples or pixels, e.g. `{_rerun_with(argv, more)}` "
              f"({cost})")
    return 130 if result.interrupted else 0


# Over this many seconds a render is announced as long when its first batch is done.
LONG_RENDER_S = 600.0


def _duration(seconds: float) -> str:
    if seconds < 90:
        return f"{seconds:.0f} s"
    if seconds < 5400:
        return f"{seconds / 60:.0f} min"
    return f"{seconds / 3600:.1f} h"


def long_render_line(estimate_s: float, spp: int, width: int, height: int, device, argv: list[str]) -> str | None:
    """One line for a render whose first batch says it will take over
    :data:`LONG_RENDER_S`: how long, and a command that takes about a minute."""
    if estimate_s <= LONG_RENDER_S:
        return None
    quick_spp = max(1, int(spp * 60.0 / estimate_s))
    return (f"torchpt: this render will take about {_duration(estimate_s)} ({spp} spp at {width}x{height} on "
            f"{device}); it goes on, and Ctrl-C keeps what it has. For a shorter one lower --spp or --resolution, "
            f"e.g. `{_rerun_with(argv, {'--spp': str(quick_spp)})}` (about {_duration(estimate_s * quick_spp / spp)})")


def cmd_scenes(args) -> int:
    from torchpt.io.loaders import list_builtin_scenes

    for name in list_builtin_scenes():
        print(name)
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="torchpt", description="torchpt: a differentiable wavefront path tracer and A-Trous denoiser in PyTorch.",
        epilog="Without a command, or with render options or a scene first, torchpt renders: "
               "`torchpt --spp 64` is `torchpt render --spp 64`.")
    parser.add_argument("--version", action="version", version=f"torchpt {__import__('torchpt').__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    add_render_parser(sub)
    try:
        from torchpt.denoise.cli import add_parser as add_denoise_parser

        add_denoise_parser(sub)
    except ImportError:  # pragma: no cover - the denoiser ships with the package
        pass
    from torchpt.bench.cli import add_parser as add_bench_parser

    add_bench_parser(sub)
    from torchpt.training.cli import add_parsers as add_training_parsers

    add_training_parsers(sub)
    from torchpt.view.cli import add_parser as add_view_parser

    add_view_parser(sub)
    sub.add_parser("scenes", help="list the built-in scenes")
    parser.commands = tuple(sub.choices)  # for main(): a first word that is no command means render
    return parser


_PYTHON_FORMATWARNING = warnings.formatwarning


def format_warning(message, category, filename, lineno, line=None) -> str:
    """torchpt's own warnings as one line (their text names the file and the problem);
    other libraries' as Python prints them."""
    if "torchpt" in Path(str(filename)).parts:
        return f"torchpt: warning: {message}\n"
    return _PYTHON_FORMATWARNING(message, category, filename, lineno, line)


def _out_of_memory(e: BaseException) -> bool:
    import torch

    text = str(e)
    return isinstance(e, (MemoryError, torch.OutOfMemoryError)) or (
        isinstance(e, RuntimeError) and ("can't allocate memory" in text or "not enough memory" in text))


# The config key each option of the cleaner-image hint sets: a --set of the same key
# would be applied after the option, so the hint drops it.
_HINT_KEYS = {"--spp": "render.spp", "--resolution": "resolution", "--device": "device"}


def _rerun_with(argv: list[str], options: dict[str, str]) -> str:
    """The command line ``torchpt ARGV`` with ``options`` set to new values: the user's
    scene, --config and other --set overrides stay, so the suggested command renders the
    same thing."""
    replaced = {_HINT_KEYS.get(flag) for flag in options}
    kept, i = [], 0
    while i < len(argv):
        flag, joined, value = argv[i].partition("=")
        if not joined:  # `--flag VALUE`: the value is the next word
            value = argv[i + 1] if i + 1 < len(argv) else ""
        if flag in options or (flag == "--set" and value.partition("=")[0].strip() in replaced):
            i += 1 if joined else 2
            continue
        kept.append(argv[i])
        i += 1
    for flag, value in options.items():
        kept += [flag, value]
    return "torchpt " + shlex.join(kept)


def _implies_render(argv: list[str], commands: tuple[str, ...]) -> bool:
    """``torchpt --spp 4`` and ``torchpt scene.yaml`` mean ``torchpt render ...``, as a bare
    ``torchpt`` does; an unknown word that names no scene is left to argparse's
    "invalid choice" (a mistyped command is reported as one)."""
    if not argv:
        return True
    first = argv[0]
    if first in commands or first in ("-h", "--help", "--version"):
        return False
    if first.startswith("-"):
        return True
    from torchpt.io.loaders import list_builtin_scenes

    return Path(first).is_file() or first in list_builtin_scenes()


def main(argv: list[str] | None = None) -> int:
    from torchpt.cpu_threads import prefer_passive_waiting

    prefer_passive_waiting()  # before anything imports torch: OpenMP reads it once, on load
    parser = build_parser()
    argv = sys.argv[1:] if argv is None else list(argv)
    if _implies_render(argv, parser.commands):
        argv = ["render", *argv]
    args = parser.parse_args(argv)
    args.argv = argv
    warnings.formatwarning = format_warning
    try:
        return _run(parser, args)
    finally:
        warnings.formatwarning = _PYTHON_FORMATWARNING


def _run(parser, args) -> int:
    try:
        if args.command == "render":
            return cmd_render(args)
        if args.command == "scenes":
            return cmd_scenes(args)
        if args.command == "denoise":
            from torchpt.denoise.cli import run

            return run(args)
        if args.command == "bench":
            from torchpt.bench.cli import run as run_bench

            return run_bench(args)
        if args.command == "train-denoiser":
            from torchpt.training.cli import run_train_denoiser

            return run_train_denoiser(args)
        if args.command == "view":
            from torchpt.view.cli import run as run_view

            return run_view(args)
        if args.command == "fit-materials":
            from torchpt.training.cli import run_fit_materials

            return run_fit_materials(args)
    except TorchptError as e:
        print(f"torchpt: error: {e}", file=sys.stderr)
        return 2
    except FileNotFoundError as e:
        print(f"torchpt: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        # Before the render started (reading the scene, building the BVH) or while the files
        # were written: a render interrupted in its batches returns what it has, saved above.
        print("torchpt: interrupted before the render began; nothing written", file=sys.stderr)
        return 130
    except (MemoryError, RuntimeError) as e:
        if not _out_of_memory(e):
            raise
        first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        print(f"torchpt: error: out of memory ({first}); lower the resolution, or the batch size with "
              "--set render.memory_budget_mb=N", file=sys.stderr)
        return 2
    parser.print_help()
    return 2


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
