"""``torchpt denoise``: denoise an EXR from its G-buffer AOVs.

``add_parser(subparsers)`` registers the subcommand; ``run(args)`` executes it and returns
an exit code. User errors raise :class:`~torchpt.errors.TorchptError` (the top-level CLI
prints them as one line).
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from torchpt.errors import ConfigError, ShapeError, TorchptError

__all__ = ["add_parser", "run", "main"]


def add_parser(subparsers) -> argparse.ArgumentParser:
    from torchpt.denoise.functional import BACKENDS, DEFAULT_PHI_COLOR, DEFAULT_PHI_NORMAL, DEFAULT_PHI_POSITION

    p = subparsers.add_parser(
        "denoise",
        help="edge-avoiding A-Trous denoise of an EXR using normal/position AOVs",
        description="Denoise COLOR.exr with the edge-avoiding A-Trous wavelet filter. "
        "Writes OUT.exr (float32) and a tone-mapped PNG next to it.",
    )
    p.add_argument("color", help="noisy linear colour image (EXR)")
    p.add_argument("--normal", required=True, help="first-hit normal AOV (EXR, 3 channels)")
    p.add_argument("--position", required=True, help="first-hit world position AOV (EXR, 3 channels)")
    p.add_argument("--albedo", help="first-hit albedo AOV; enables albedo demodulation")
    p.add_argument("--variance", help="per-pixel colour variance (1 or C channels); enables SVGF weighting")
    p.add_argument("--out", required=True, help="output EXR path")
    p.add_argument("--png", help="PNG path (default: OUT with .png); 'none' to skip")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--filter-size", type=int, help="footprint in pixels; picks the smallest L with 4(2^L-1)+1 >= F")
    g.add_argument("--levels", type=int, help="number of levels L (default 5)")
    p.add_argument("--phi-color", type=float, default=DEFAULT_PHI_COLOR)
    p.add_argument("--phi-normal", type=float, default=DEFAULT_PHI_NORMAL)
    p.add_argument("--phi-position", type=float, default=DEFAULT_PHI_POSITION)
    p.add_argument("--color-decay", type=float, default=0.5)
    p.add_argument("--sigma-luminance", type=float, default=4.0)
    p.add_argument("--no-demodulate", action="store_true", help="ignore --albedo for demodulation")
    p.add_argument("--device", default="cpu", help="torch device (cpu, cuda, cuda:1, ...)")
    p.add_argument("--backend", default="auto", choices=BACKENDS)
    p.add_argument("--half", action="store_true", help="write the EXR as half floats")
    p.add_argument("--tonemap", default="aces", choices=("clamp", "reinhard", "aces"))
    p.add_argument("--exposure", type=float, default=0.0, help="PNG exposure in stops")
    p.set_defaults(func=run)
    return p


def _load(name: str, path: str | None, shape_hw: tuple[int, int] | None, channels: tuple[int, ...] | None):
    from torchpt.io.images import read_image

    if path is None:
        return None
    img = read_image(path)
    if shape_hw is not None and img.shape[:2] != shape_hw:
        raise ShapeError(
            f"--{name} {path}: expected {shape_hw[0]}x{shape_hw[1]} pixels (as the colour image), "
            f"got {img.shape[0]}x{img.shape[1]}"
        )
    if channels is not None and img.shape[2] not in channels:
        if img.shape[2] > max(channels):
            img = img[:, :, : max(channels)]  # drop alpha
        else:
            want = " or ".join(map(str, channels))
            raise ShapeError(f"--{name} {path}: expected {want} channels, got {img.shape[2]}")
    return img


def run(args: argparse.Namespace) -> int:
    import torch

    from torchpt.denoise.settings import DenoiseSettings, denoise_image
    from torchpt.io.images import write_image
    from torchpt.tonemap import tonemap

    color = _load("color", args.color, None, None)
    if color.shape[2] == 4:
        color = color[:, :, :3]
    hw = color.shape[:2]
    nc = color.shape[2]
    normal = _load("normal", args.normal, hw, (3,))
    position = _load("position", args.position, hw, (3,))
    albedo = _load("albedo", args.albedo, hw, (1, nc))
    variance = _load("variance", args.variance, hw, (1, nc))
    try:
        settings = DenoiseSettings(
            levels=args.levels,
            filter_size=args.filter_size,
            phi_color=args.phi_color,
            phi_normal=args.phi_normal,
            phi_position=args.phi_position,
            color_decay=args.color_decay,
            demodulate_albedo=albedo is not None and not args.no_demodulate,
            use_variance=variance is not None,
            sigma_luminance=args.sigma_luminance,
            backend=args.backend,
        )
    except ConfigError:
        raise
    try:
        device = torch.device(args.device)
    except RuntimeError as e:
        raise ConfigError(f"--device {args.device!r}: {e}") from e
    if device.type == "cuda" and not torch.cuda.is_available():
        raise ConfigError(f"--device {args.device}: CUDA is not available")
    t0 = time.perf_counter()
    ct = torch.from_numpy(color).to(device)
    out = denoise_image(ct, normal, position, albedo, variance, settings=settings, device=device)
    out = out.cpu().numpy()
    dt = time.perf_counter() - t0
    meta = {f"torchpt:denoise:{k}": (v if v is not None else "none") for k, v in settings.to_dict().items()}
    meta["torchpt:denoise:source"] = str(args.color)
    out_path = Path(args.out)
    if out_path.suffix.lower() != ".exr":
        raise ConfigError(f"--out {out_path}: expected an .exr path")
    write_image(out_path, out, meta, half=args.half)
    png = args.png if args.png is not None else str(out_path.with_suffix(".png"))
    if png.lower() != "none":
        write_image(png, tonemap(out, args.tonemap, args.exposure))
    print(f"denoised {args.color} ({hw[1]}x{hw[0]}) in {dt * 1e3:.1f} ms -> {out_path}" + ("" if png.lower() == "none" else f", {png}"))
    return 0


def main(argv: list[str] | None = None) -> int:
    """Standalone entry (``python -m torchpt.denoise.cli denoise ...``) for tests and scripts."""
    parser = argparse.ArgumentParser(prog="torchpt")
    sub = parser.add_subparsers(dest="command", required=True)
    add_parser(sub)
    args = parser.parse_args(argv)
    try:
        return args.func(args)
    except TorchptError as e:
        print(f"error: {e}")
        return 2


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
