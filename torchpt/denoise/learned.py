"""The learned À-Trous denoiser: a small network predicts the filter's parameters per
pixel; the filter itself is the unchanged edge-avoiding À-Trous of :func:`atrous`.

:class:`ParamNet` reads scale-free features of the inputs (:func:`net_features`) and
returns, per pixel, for every level i of the filter:

* multipliers of the three edge-stopping φ's, φ_c,i(p), φ_n,i(p), φ_x,i(p) = the
  normalized defaults × exp(±:data:`AMPLITUDE`·tanh(·)) (so a φ moves at most a factor
  e^3 ≈ 20 either way from the hand-tuned value), and
* blend weights w_0(p) … w_L(p) (a softmax): the output is Σ_i w_i(p)·c_i(p), c_0 the
  input and c_i the filter's level-i image, so a pixel may stop at the level that suits
  it (kernel-predicting denoisers blend their scales the same way).

:class:`LearnedATrous` runs the network and hands the maps and the blend weights to
:func:`atrous`: on CUDA without autograd the fused kernels filter with the per-pixel
φ's and sum the blend inside the level kernels; elsewhere the torch reference does both.
The network runs at half resolution (its maps are upsampled bilinearly), which keeps it a
fraction of the filter's own cost. Its last layer starts at zero, with the blend on c_L,
so an untrained model is close to the default filter (92 % of its weight on c_L).

Shipped weights: ``torchpt/denoise/weights/learned_atrous.safetensors``
(:meth:`LearnedATrous.pretrained`), trained by ``torchpt train-denoiser --config
configs/train/denoiser-net.yaml`` on procedural scenes (:mod:`torchpt.training.procedural`).
A weights file is a safetensors file (:mod:`torchpt.denoise.safetensors_file`: plain
tensors and strings, nothing in it is executed): the network's ``state_dict`` as tensors,
and as metadata the ``format`` tag, the ``version`` and the network's shape (``levels``,
``width``, ``downsample``). Anything else is refused with a :class:`WeightsError`.
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import TYPE_CHECKING, Any

import torch
import torch.nn.functional as F
from torch import nn
from torch.profiler import record_function

from torchpt.denoise import features as feat
from torchpt.denoise.functional import atrous
from torchpt.denoise.level import luminance
from torchpt.denoise.params import BACKENDS, check_levels
from torchpt.denoise.safetensors_file import read_safetensors, write_safetensors
from torchpt.errors import ConfigError, ShapeError, TensorFileError

if TYPE_CHECKING:
    from torchpt.denoise.graph import AtrousGraph

__all__ = ["ParamNet", "LearnedATrous", "WeightsError", "learned_model", "net_features", "PRETRAINED", "AMPLITUDE", "FORMAT",
           "METADATA_KEYS", "N_FEATURES"]

#: A φ moves at most a factor exp(AMPLITUDE) from its default, either way.
AMPLITUDE = 3.0
#: The ``format`` tag of a weights file.
FORMAT = "torchpt-learned-atrous"
VERSION = 1
#: The shipped weights.
PRETRAINED = Path(__file__).with_name("weights") / "learned_atrous.safetensors"
#: The metadata keys of a weights file (every one required, no other allowed).
METADATA_KEYS = ("format", "version", "levels", "width", "downsample")
#: Channels of :func:`net_features`.
N_FEATURES = 14


class WeightsError(ConfigError):
    """A weights file that is missing, unreadable or not a learned À-Trous model."""


def _pickle_hint(path: Path) -> str:
    """A hint for a refused file that starts like torch.save's zip container."""
    try:
        with open(path, "rb") as f:
            if f.read(2) != b"PK":
                return ""
    except OSError:
        return ""
    return " (it looks like a torch.save file: weights files are safetensors; write one with LearnedATrous.save)"


def _short(v: object) -> str:
    """A value from a weights file, quoted and shortened for a message."""
    return repr(v if not isinstance(v, str) or len(v) <= 20 else v[:20] + "…")


def _box3(t: torch.Tensor) -> torch.Tensor:
    return F.avg_pool2d(F.pad(t, (1, 1, 1, 1), mode="replicate"), 3, stride=1)


def net_features(color: torch.Tensor, normal: torch.Tensor, position: torch.Tensor,
                 albedo: torch.Tensor | None) -> torch.Tensor:
    """The network's input, B×:data:`N_FEATURES`×H×W, all scale-free (the same for a
    scene at any size or exposure):

    log(1 + demodulated colour / mean luminance) (3), albedo (3, clamped to [0, 1]),
    normal (3), log(1 + distance to the right / lower neighbour's hit in median pixel
    footprints) (2), log(1 + the 3×3 luminance variance of that colour) (1, the noise
    level: a renderer's variance is not needed, so any render can be filtered), and
    masks of pixels with a hit and of specular first hits (2).
    """
    px = torch.ones(1, device=color.device, dtype=color.dtype)
    nz = feat.normalize(color, normal, position, albedo, px, albedo_eps=1e-3)
    c = torch.nan_to_num(color / nz.albedo, nan=0.0, posinf=0.0, neginf=0.0).clamp(0.0, 1e4)
    valid = (nz.normal.square().sum(1, keepdim=True) > 0.25).to(c.dtype)
    a = torch.ones_like(c) if albedo is None else torch.nan_to_num(albedo.to(c.dtype)).clamp(0.0, 1.0).expand_as(c)
    specular = (a.amax(1, keepdim=True) < feat.SPECULAR_ALBEDO).to(c.dtype) * valid
    x = nz.position
    dxr = (F.pad(x, (0, 1, 0, 0), mode="replicate")[..., 1:] - x).square().sum(1, keepdim=True).sqrt()
    dxd = (F.pad(x, (0, 0, 0, 1), mode="replicate")[..., 1:, :] - x).square().sum(1, keepdim=True).sqrt()
    lum = luminance(c)
    var = (_box3(lum * lum) - _box3(lum).square()).clamp_min(0.0)
    edges = torch.log1p(torch.cat([dxr, dxd], 1).clamp(max=1e4))
    return torch.cat([torch.log1p(c), a, nz.normal, edges, torch.log1p(var), valid, specular], 1)


class ParamNet(nn.Module):
    """Features → per-pixel parameters of an L-level filter (see the module doc).

    Three 3×3 convolutions (dilations 1, 2, 4: a 15-pixel receptive field at half
    resolution) of ``width`` channels and a 1×1 head. ``forward(features)`` returns
    ``(log_multipliers B×3L×H×W in [−AMPLITUDE, AMPLITUDE] (colour, normal, position
    planes, level-major), blend B×(L+1)×H×W summing to 1)``.
    """

    def __init__(self, levels: int = 5, width: int = 24, downsample: int = 2) -> None:
        super().__init__()
        self.levels = check_levels(levels, "levels")
        if self.levels < 1:
            raise ConfigError(f"ParamNet needs at least one level, got {levels}")
        if not (isinstance(width, int) and 1 <= width <= 256):
            raise ConfigError(f"ParamNet width must be an integer in [1, 256], got {width!r}")
        if downsample not in (1, 2, 4):
            raise ConfigError(f"ParamNet downsample must be 1, 2 or 4, got {downsample!r}")
        self.width, self.downsample = width, downsample
        self.body = nn.Sequential(
            nn.Conv2d(N_FEATURES, width, 3, padding=1), nn.ReLU(),
            nn.Conv2d(width, width, 3, padding=2, dilation=2), nn.ReLU(),
            nn.Conv2d(width, width, 3, padding=4, dilation=4), nn.ReLU(),
        )
        self.head = nn.Conv2d(width, 4 * self.levels + 1, 1)
        nn.init.zeros_(self.head.weight)
        with torch.no_grad():
            self.head.bias.zero_()
            self.head.bias[-1] = 4.0  # start on the last level: the default filter

    def config(self) -> dict[str, int]:
        return {"levels": self.levels, "width": self.width, "downsample": self.downsample}

    def forward(self, features: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        h, w = features.shape[-2:]
        f = features
        if self.downsample > 1:
            f = F.avg_pool2d(f, self.downsample, ceil_mode=True)
        out = self.head(self.body(f))
        if self.downsample > 1:
            out = F.interpolate(out, size=(h, w), mode="bilinear", align_corners=False)
        n = 3 * self.levels
        return AMPLITUDE * torch.tanh(out[:, :n]), torch.softmax(out[:, n:], dim=1)


def _check_color(color) -> None:
    if not isinstance(color, torch.Tensor) or color.dim() != 4 or color.shape[1] != 3:
        raise ShapeError(f"color: the learned denoiser takes B×3×H×W, got "
                         f"{tuple(color.shape) if isinstance(color, torch.Tensor) else type(color).__name__}")


class LearnedATrous(nn.Module):
    """The À-Trous filter with per-pixel parameters predicted by a :class:`ParamNet`.

    ``forward(color, normal, position, albedo=None, variance=None)`` takes what
    :func:`atrous` takes (B×C×H×W each; C = 3) and returns B×3×H×W in ``color``'s dtype.
    ``variance`` is accepted for a uniform call but not used: the network estimates the
    noise from the colour itself. The φ's are in the units of ``features="normalized"``
    (the filter runs in that form), with its defaults as the centre of each range.
    ``backend``: the filter's, as in :func:`atrous` ("auto": the fused kernels on CUDA
    when nothing needs a gradient).
    """

    def __init__(self, levels: int = 5, width: int = 24, downsample: int = 2, *, backend: str = "auto") -> None:
        super().__init__()
        if backend not in BACKENDS:
            raise ConfigError(f"backend must be one of {BACKENDS}, got {backend!r}")
        self.net = ParamNet(levels, width, downsample)
        self.levels = self.net.levels
        self.backend = backend
        d = feat.NORMALIZED_DEFAULTS
        self.base = (d["phi_color"], d["phi_normal"], d["phi_position"])

    def parameter_maps(self, color: torch.Tensor, normal: torch.Tensor, position: torch.Tensor,
                       albedo: torch.Tensor | None = None) -> dict[str, torch.Tensor]:
        """The maps handed to :func:`atrous`: ``phi_color``, ``phi_normal``,
        ``phi_position`` (B×L×H×W, φ_c before the per-level decay) and ``blend``
        (B×(L+1)×H×W)."""
        wdt = torch.float64 if color.dtype == torch.float64 else torch.float32
        c, n, x = color.to(wdt), normal.to(wdt), position.to(wdt)
        a = None if albedo is None else albedo.to(wdt)
        with record_function("learned:network"):
            logm, blend = self.net(net_features(c, n, x, a).to(next(self.parameters()).dtype))
        logm, blend = logm.to(wdt), blend.to(wdt)
        L = self.levels
        return {"phi_color": self.base[0] * torch.exp(logm[:, 0:L]),
                "phi_normal": self.base[1] * torch.exp(logm[:, L:2 * L]),
                "phi_position": self.base[2] * torch.exp(logm[:, 2 * L:3 * L]), "blend": blend}

    def forward(self, color: torch.Tensor, normal: torch.Tensor, position: torch.Tensor,
                albedo: torch.Tensor | None = None, variance: torch.Tensor | None = None) -> torch.Tensor:
        _check_color(color)
        return self._filter(color, normal, position, albedo, backend=self.backend)

    def _filter(self, color, normal, position, albedo, **atrous_options) -> torch.Tensor:
        """The network's maps, then the filter they parameterise."""
        maps = self.parameter_maps(color, normal, position, albedo)
        return atrous(color, normal, position, albedo=albedo, levels=self.levels, features="normalized",
                      **atrous_options, **maps)

    def graph(self, color: torch.Tensor, normal: torch.Tensor, position: torch.Tensor,
              albedo: torch.Tensor | None = None) -> "AtrousGraph":
        """The whole call — the network, its φ maps and the fused filter — on these CUDA
        tensors, captured as one CUDA graph (:class:`~torchpt.denoise.AtrousGraph`: write
        each frame into the tensors in place, call it, read its output). The network's
        weights are read at every replay, so the graph follows an optimiser; there is no
        gradient through it, and non-finite colour pixels are not counted."""
        from torchpt.denoise.graph import capture_run, check_fused

        _check_color(color)
        if self.backend == "torch":
            raise ConfigError("LearnedATrous.graph captures the fused kernels: build the model with backend 'auto' "
                              "or 'triton'")
        check_fused(color, normal, position, albedo, self.levels, {})
        if next(self.parameters()).device != color.device:
            raise ConfigError(f"LearnedATrous.graph: the model is on {next(self.parameters()).device}, "
                              f"the images on {color.device}; move it with .to(device)")

        def run():
            return [self._filter(color, normal, position, albedo, backend="triton", warn_nonfinite=False)], None, ()

        return capture_run(run, color, normal, position, albedo)

    # ------------------------------------------------------------------ weights files
    def state(self) -> dict[str, Any]:
        """What a weights file holds: format, version, the network's shape, its tensors."""
        return {"format": FORMAT, "version": VERSION, "config": self.net.config(),
                "state_dict": {k: v.detach().cpu() for k, v in self.net.state_dict().items()}}

    def metadata(self) -> dict[str, str]:
        """The weights file's metadata (strings, as safetensors stores them): the keys
        :data:`METADATA_KEYS`."""
        return {"format": FORMAT, "version": str(VERSION),
                **{k: str(v) for k, v in self.net.config().items()}}

    def save(self, path: str | Path) -> Path:
        """Write the weights file (safetensors, atomically)."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        try:
            return write_safetensors(path, self.state()["state_dict"], self.metadata())
        except TensorFileError as e:
            raise WeightsError(str(e)) from None

    @classmethod
    def load(cls, path: str | Path, map_location: str | torch.device = "cpu", *,
             backend: str = "auto") -> "LearnedATrous":
        """A model from a weights file written by :meth:`save` (``backend`` as in the
        constructor). A missing or malformed file, another format or version, or tensors
        that do not fit raise :class:`WeightsError` naming the file."""
        path = Path(path)
        if not path.is_file():
            raise WeightsError(f"{path}: weights file not found")
        try:
            content = read_safetensors(path)
        except TensorFileError as e:
            raise WeightsError(f"{e}{_pickle_hint(path)}") from None
        meta = content.metadata
        if meta.get("format") != FORMAT:
            raise WeightsError(f"{path}: not a learned À-Trous weights file (metadata format {FORMAT!r} expected)")
        if meta.get("version") != str(VERSION):
            raise WeightsError(f"{path}: weights version {_short(meta.get('version'))}; this torchpt reads {VERSION}")
        extra = sorted(set(meta) - set(METADATA_KEYS))
        if extra:
            raise WeightsError(f"{path}: metadata {_short(extra[0])} is not one of {', '.join(METADATA_KEYS)}")
        cfg = {}
        for k in ("levels", "width", "downsample"):
            if k not in meta:
                raise WeightsError(f"{path}: metadata {k!r} (the network's shape) is missing")
            if not re.fullmatch(r"[0-9]{1,4}", meta[k]):
                raise WeightsError(f"{path}: metadata {k!r} must be a whole number, got {_short(meta[k])}")
            cfg[k] = int(meta[k])
        if backend not in BACKENDS:
            raise ConfigError(f"backend must be one of {BACKENDS}, got {backend!r}")
        try:
            model = cls(**cfg, backend=backend)
        except ConfigError as e:
            raise WeightsError(f"{path}: {e}") from None
        sd = content.tensors
        try:
            model.net.load_state_dict(sd)
        except RuntimeError as e:
            raise WeightsError(f"{path}: the tensors do not fit the network {cfg}: {e}") from None
        bad = [k for k, v in sd.items() if v.is_floating_point() and not bool(torch.isfinite(v).all())]
        if bad:
            raise WeightsError(f"{path}: non-finite values in {', '.join(bad)}")
        return model.to(map_location)

    @classmethod
    def pretrained(cls, map_location: str | torch.device = "cpu", *, backend: str = "auto") -> "LearnedATrous":
        """The shipped model (:data:`PRETRAINED`), in eval mode."""
        return cls.load(PRETRAINED, map_location, backend=backend).eval()

    def extra_repr(self) -> str:
        return f"levels={self.levels}, features='normalized', backend={self.backend!r}"


_LOADED: dict[tuple[str, str, float], LearnedATrous] = {}


def learned_model(weights: str | Path | None = None, device: str | torch.device = "cpu") -> LearnedATrous:
    """The model of weights file ``weights`` (None: the shipped one) on ``device``, in
    eval mode; read once per file, device and modification time."""
    path = Path(weights) if weights is not None else PRETRAINED
    mtime = path.stat().st_mtime if path.is_file() else -1.0
    key = (str(path.resolve()), str(device), mtime)
    if key not in _LOADED:
        _LOADED[key] = LearnedATrous.load(path, device).to(device).eval()
    return _LOADED[key]
