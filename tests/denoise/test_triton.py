"""The fused Triton kernel equals the torch path (run on CPU through TRITON_INTERPRET=1)."""

from __future__ import annotations

import importlib.util
import os
import subprocess
import sys

import pytest
import torch

pytestmark = pytest.mark.skipif(importlib.util.find_spec("triton") is None, reason="triton not installed")

_CODE = r"""
import warnings, torch
from torchpt.denoise import functional as Fn, triton_atrous as T
torch.manual_seed(0)
B, H, W, L = 2, 13, 19, 3
c = torch.rand(B, 3, H, W) * 2
n = torch.nn.functional.normalize(torch.randn(B, 3, H, W), dim=1)
x = torch.rand(B, 3, H, W)
pc, pn, px = (torch.full((L,), v) for v in (0.6, 0.3, 0.7))
# non-contiguous normal, fp16 position
nt = n.transpose(2, 3).contiguous().transpose(2, 3)
got = T.atrous_triton(c, nt, x.half(), pc, pn, px, 0.5, None, True)
ref = Fn.atrous(c, n, x.half().float(), levels=L, phi_color=0.6, phi_normal=0.3, phi_position=0.7,
                backend="torch", return_levels=True).levels
for g, r in zip(got, ref):
    torch.testing.assert_close(g, r, rtol=1e-4, atol=1e-5)
c[0, :, 4, 5] = float("nan"); c[1, 1, 0, 0] = float("inf")
m = torch.isfinite(c).all(1, keepdim=True)
got = T.atrous_triton(torch.where(m, c, 0.0), n, x, pc, pn, px, 0.5, m.float(), False)[0]
with warnings.catch_warnings():
    warnings.simplefilter("ignore")
    ref = Fn.atrous(c, n, x, levels=L, phi_color=0.6, phi_normal=0.3, phi_position=0.7, backend="torch")
torch.testing.assert_close(got, ref, rtol=1e-4, atol=1e-5)
print("PASS")
"""


def test_triton_kernel_matches_torch_in_interpreter():
    env = dict(os.environ, TRITON_INTERPRET="1")
    root = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    env["PYTHONPATH"] = root + os.pathsep + env.get("PYTHONPATH", "")
    r = subprocess.run([sys.executable, "-c", _CODE], capture_output=True, text=True, env=env, timeout=300)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "PASS" in r.stdout


def test_auto_backend_stays_torch_on_cpu():
    from torchpt.denoise.functional import _triton_wanted

    t = torch.zeros(1, 3, 4, 4)
    assert not _triton_wanted("auto", [t])
    assert not _triton_wanted("torch", [t])


@pytest.mark.cuda
def test_triton_cuda_matches_torch():
    if not torch.cuda.is_available():
        pytest.skip("no CUDA")
    from torchpt.denoise import atrous

    g = torch.Generator(device="cuda").manual_seed(0)
    c = torch.rand(1, 3, 67, 131, device="cuda", generator=g)
    n = torch.nn.functional.normalize(torch.randn(1, 3, 67, 131, device="cuda", generator=g), dim=1)
    x = torch.rand(1, 3, 67, 131, device="cuda", generator=g)
    a = atrous(c, n, x, levels=6, backend="triton")
    b = atrous(c, n, x, levels=6, backend="torch")
    torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-5)


def test_triton_not_chosen_when_phis_need_grad(monkeypatch):
    from torchpt.denoise import functional as Fn

    t = torch.zeros(1, 3, 4, 4)
    phi = torch.ones(1, requires_grad=True)
    monkeypatch.setattr(torch.Tensor, "is_cuda", property(lambda self: True))
    monkeypatch.setattr("torchpt.denoise.triton_atrous.available", lambda: True)
    assert Fn._triton_wanted("auto", [t])
    assert not Fn._triton_wanted("auto", [t, phi])
    with torch.no_grad():
        assert Fn._triton_wanted("auto", [t, phi])
