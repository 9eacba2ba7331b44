"""``torchpt denoise``: denoise an EXR from its G-buffer AOVs.

``add_parser(subparsers)`` registers the subcommand; ``run(args)`` executes it and returns
an exit code. User errors raise :class:`~torchpt.errors.TorchptError` (the top-level CLI
prints them as one line).
"""

from __future__ import annotations

import argparse
import sys
import time
import warnings
from pathlib import Path

import numpy as np

from torchpt.errors import ConfigError, ShapeError, TorchptError

__all__ = ["add_parser", "run", "main"]


def add_parser(subparsers) -> argparse.ArgumentParser:
    from torchpt.denoise.features import NORMALIZED_DEFAULTS as ND
    from torchpt.denoise.params import BACKENDS, FEATURES
    from torchpt.denoise.settings import RAW_DEFAULTS as RD

    p = subparsers.add_parser(
        "denoise",
        help="edge-avoiding A-Trous denoise of an EXR using normal/position AOVs",
        description="Denoise COLOR.exr with the edge-avoiding A-Trous wavelet filter. "
        "Writes OUT.exr (float32) and a tone-mapped PNG next to it.",
    )
    p.add_argument("color", help="noisy linear colour image (EXR, RGB or RGBA: the alpha is copied to the output "
                   "unfiltered); an 8-bit PNG/JPEG is decoded from sRGB to linear, with a note")
    p.add_argument("--normal", required=True, help="first-hit normal AOV (float EXR, 3 channels)")
    p.add_argument("--position", required=True, help="first-hit world position AOV (float EXR, 3 channels)")
    p.add_argument("--albedo", help="first-hit albedo AOV (3 channels, or 1 used for R, G and B); "
                   "enables albedo demodulation")
    p.add_argument("--variance", help="per-pixel colour variance (float EXR, 1 or 3 channels); enables SVGF weighting")
    p.add_argument("--out", required=True, help="output EXR path")
    p.add_argument("--png", help="PNG path (default: OUT with .png); 'none' to skip")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--filter-size", type=int,
                   help="footprint in pixels, 1 to 262141; picks the smallest L with 4(2^L-1)+1 >= F")
    g.add_argument("--levels", type=int, help="number of levels L, 0 to 16 (default 5)")
    p.add_argument("--settings", metavar="FILE",
                   help="denoiser settings from a YAML file: its denoise: block (a render config, or the "
                        "denoise.yaml of `torchpt train-denoiser`) or a bare mapping; the options below "
                        "override it. Its demodulate_albedo / use_variance then decide whether --albedo / "
                        "--variance are used, and require them when true")
    # The options default to None, so that only the ones given override --settings.
    phi = "; finite and > 0 (values beyond 1e-20 .. 1e20 act as those bounds)"
    p.add_argument("--features", choices=FEATURES,
                   help="normalized (default): scale-free distances, one set of phi's for any scene scale; "
                        "raw: the original formula, phi's in the units of the inputs")

    def phi_help(what: str, key: str) -> str:
        return f"{what} (default {ND[key]} normalized, {RD[key]} raw){phi}"

    p.add_argument("--phi-color", type=float, help=phi_help("colour edge-stopping phi_c", "phi_color"))
    p.add_argument("--phi-normal", type=float, help=phi_help("normal edge-stopping phi_n", "phi_normal"))
    p.add_argument("--phi-position", type=float, help=phi_help("position edge-stopping phi_x", "phi_position"))
    p.add_argument("--color-decay", type=float,
                   help="phi_c at level i is phi_c * decay^i; finite and > 0 (default 0.5)")
    p.add_argument("--sigma-luminance", type=float, help="SVGF sigma_l with --variance; finite and > 0 (default 4)")
    p.add_argument("--no-demodulate", action="store_true", help="ignore --albedo for demodulation")
    p.add_argument("--model", choices=("atrous", "learned"),
                   help="atrous (default): the filter with the phi's; learned: the same filter with per-pixel "
                        "phi's from the shipped network (docs/denoiser.md)")
    p.add_argument("--weights", metavar="FILE", help="weights file of --model learned (default: the shipped one)")
    p.add_argument("--device", default="cpu", help="torch device (cpu, cuda, cuda:1, ...; default: cpu)")
    p.add_argument("--backend", choices=BACKENDS, help="default: auto")
    p.add_argument("--half", action="store_true", help="write the EXR as half floats")
    p.add_argument("--tonemap", default="clamp", choices=("clamp", "reinhard", "aces"),
                   help="PNG tone mapping (default: clamp, as torchpt render)")
    p.add_argument("--exposure", type=float, default=0.0, help="PNG exposure in stops (default: 0)")
    p.set_defaults(func=run)
    return p


# What each input may hold: accepted channel counts, what they mean (for the messages and
# --help), and whether an integer-format file (PNG, JPEG, 8/16-bit TIFF) is a colour to
# decode from sRGB or data that only a float image (EXR) can carry.
_INPUTS = {
    "color": ((3, 4), "3 (RGB) or 4 (RGBA; the alpha is copied to the output unfiltered)", "srgb"),
    "normal": ((3, 4), "3 (XYZ; a 4th, alpha, is ignored)", "reject"),
    "position": ((3, 4), "3 (XYZ; a 4th, alpha, is ignored)", "reject"),
    "albedo": ((1, 3, 4), "1 (grey, used for every colour channel), 3 (RGB) or 4 (RGBA; alpha ignored)", "srgb"),
    "variance": ((1, 3), "1 (luminance variance) or 3 (per-channel variance)", "reject"),
}


def _note(text: str) -> None:
    print(f"torchpt: {text}", file=sys.stderr)


def _load(name: str, path: str | None, shape_hw: tuple[int, int] | None):
    """Read one input; returns (H×W×C float32 linear array or None, source encoding).

    The encoding is "linear" for float files and "srgb" for integer colour files, which
    are decoded here; every other mismatch is a ShapeError / ConfigError naming the file.
    """
    from torchpt.io.images import read_image_info
    from torchpt.tonemap import srgb_to_linear

    if path is None:
        return None, None
    what = "colour image" if name == "color" else f"--{name}"
    channels, meaning, integer_rule = _INPUTS[name]
    img, is_float = read_image_info(path)
    if shape_hw is not None and img.shape[:2] != shape_hw:
        raise ShapeError(
            f"{what} {path}: expected {shape_hw[0]}x{shape_hw[1]} pixels (as the colour image), "
            f"got {img.shape[0]}x{img.shape[1]}"
        )
    nc = img.shape[2]
    if nc not in channels:
        raise ShapeError(f"{what} {path}: has {nc} channel(s); expected {meaning}")
    encoding = "linear"
    if not is_float:
        if integer_rule == "reject":
            raise ConfigError(
                f"{what} {path}: expected a float image (EXR) of {name} data, got an integer-format file "
                "(an 8-bit preview such as a PNG cannot hold it)"
            )
        # an integer file holds display-encoded colour: decode it (alpha is linear already)
        rgb = srgb_to_linear(img[:, :, :3]) if nc >= 3 else srgb_to_linear(img)
        img = np.concatenate([rgb, img[:, :, 3:]], axis=2) if nc == 4 else rgb
        img = np.ascontiguousarray(img, dtype=np.float32)
        encoding = "srgb"
        _note(f"note: {what} {path} is an integer-format image; decoded from sRGB to linear "
              "(denoise the renderer's float EXR for full range)")
    return img, encoding


# ConfigError messages of DenoiseSettings name config keys; on the command line the
# options say it better.
_OPTION_OF_KEY = {
    f"denoise.{k}": "--" + k.replace("_", "-")
    for k in ("levels", "filter_size", "phi_color", "phi_normal", "phi_position", "color_decay", "sigma_luminance",
              "model", "weights")
}


def _settings_file(path: str) -> dict:
    """The denoiser mapping of a ``--settings`` file: its ``denoise:`` block, or the file's
    mapping when it has none."""
    from torchpt.config import read_yaml_file

    data = read_yaml_file(path)
    if "denoise" in data:
        data = data["denoise"]
        if data is None or data is True:
            data = {}
        if not isinstance(data, dict):
            raise ConfigError(f"--settings {path}: denoise: expected a mapping of denoiser settings")
    return data


def _settings(args: argparse.Namespace):
    """DenoiseSettings from --settings and the options; errors name the option or the file."""
    from torchpt.denoise.settings import DenoiseSettings

    given = {k: getattr(args, k) for k in ("levels", "filter_size", "features", "phi_color", "phi_normal",
                                           "phi_position", "color_decay", "sigma_luminance", "backend", "model",
                                           "weights")
             if getattr(args, k) is not None}
    if args.settings:
        file_data = _settings_file(args.settings)
        try:  # the file as written must be valid on its own
            from_file = DenoiseSettings.from_mapping(file_data, "denoise")
        except ConfigError as e:
            raise ConfigError(f"--settings {args.settings}: {e}") from None
        # The file says which inputs its phi's were chosen for: they must be given.
        for key, option in (("demodulate_albedo", "--albedo"), ("use_variance", "--variance")):
            given_input = getattr(args, option[2:]) is not None
            if getattr(from_file, key) and not given_input and not (key == "demodulate_albedo" and args.no_demodulate):
                raise ConfigError(f"--settings {args.settings}: {key} is true, so its settings were chosen "
                                  f"for a filter that reads {option}: pass {option}"
                                  + (" (or --no-demodulate)" if key == "demodulate_albedo" else ""))
            if not getattr(from_file, key) and given_input:
                _note(f"note: {option} is not used: --settings {args.settings} has {key}: false")
        if "levels" in given or "filter_size" in given:  # one of them chooses the levels
            file_data = {k: v for k, v in file_data.items() if k not in ("levels", "filter_size")}
        merged = {**file_data, **given, "demodulate_albedo": from_file.demodulate_albedo and not args.no_demodulate,
                  "use_variance": from_file.use_variance}
    else:
        merged = {**given, "demodulate_albedo": args.albedo is not None and not args.no_demodulate,
                  "use_variance": args.variance is not None}
    try:
        return DenoiseSettings.from_mapping(merged, "denoise")
    except ConfigError as e:
        msg = str(e)
        for key, opt in _OPTION_OF_KEY.items():
            msg = msg.replace(key, opt)
        raise ConfigError(f"--settings {args.settings} with the options: {msg}" if args.settings else msg) from None


def run(args: argparse.Namespace) -> int:
    import torch

    from torchpt.denoise.functional import NonFiniteInputWarning
    from torchpt.denoise.image import denoise_image
    from torchpt.io.images import write_image
    from torchpt.tonemap import tonemap

    settings = _settings(args)
    # What is checked when the outputs are written is checked first, so that a bad
    # option fails before the work rather than with half of the outputs written.
    from torchpt.api import resolve_device
    from torchpt.io.images import prepare_output_folder
    from torchpt.tonemap import check_tonemap

    out_path = Path(args.out)
    if out_path.suffix.lower() != ".exr":
        raise ConfigError(f"--out {out_path}: expected an .exr path")
    png = args.png if args.png is not None else str(out_path.with_suffix(".png"))
    if png.lower() != "none":
        try:
            check_tonemap(args.tonemap, args.exposure)
        except ConfigError as e:
            raise ConfigError(f"--tonemap / --exposure: {e}") from None
    for path, option in ((out_path, "--out"), (Path(png), "--png")):
        if option == "--png" and png.lower() == "none":
            continue
        if path.is_dir():
            raise ConfigError(f"{option} {path}: is a folder; give an image file name")
        prepare_output_folder(path.parent, f"{option} {path}: output folder")
    try:
        device = resolve_device(args.device)
    except ConfigError as e:
        raise ConfigError(f"--device: {e}") from None
    color, color_encoding = _load("color", args.color, None)
    alpha = None
    if color.shape[2] == 4:
        color, alpha = np.ascontiguousarray(color[:, :, :3]), color[:, :, 3:]
    hw = color.shape[:2]
    normal, _ = _load("normal", args.normal, hw)
    position, _ = _load("position", args.position, hw)
    albedo, _ = _load("albedo", args.albedo, hw)
    variance, _ = _load("variance", args.variance, hw)
    normal, position = normal[:, :, :3], position[:, :, :3]
    if albedo is not None:
        albedo = albedo[:, :, :3]
    n_neg = int((color < 0).any(axis=2).sum())
    if n_neg:
        _note(f"warning: colour image {args.color}: {n_neg} pixel(s) have negative values; they are "
              "filtered as they are (the PNG shows them as 0)")
    t0 = time.perf_counter()
    ct = torch.from_numpy(color).to(device)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", NonFiniteInputWarning)
        out = denoise_image(ct, normal, position, albedo, variance, settings=settings, device=device)
    for w in caught:
        if issubclass(w.category, NonFiniteInputWarning):
            _note(f"warning: colour image {args.color}: {str(w.message).removeprefix('atrous: ')}")
        else:
            warnings.warn_explicit(w.message, w.category, w.filename, w.lineno)
    out = out.cpu().numpy()
    dt = time.perf_counter() - t0
    meta = settings.metadata()
    meta["torchpt:denoise:source"] = str(args.color)
    if color_encoding == "srgb":
        meta["torchpt:denoise:source_encoding"] = "srgb (decoded to linear)"
    write_image(out_path, out if alpha is None else np.concatenate([out, alpha], axis=2), meta, half=args.half)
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
