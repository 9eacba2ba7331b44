"""Property: a corrupted scene file either loads and renders a finite image, or fails
with one :class:`TorchptError` whose message names the file. Never another exception
(a deep traceback), and never a NaN or Inf pixel.

The corruptions are what hand-edited scenes get wrong: a number replaced by an extreme
or non-finite one, a token replaced by a keyword or stray punctuation, a line deleted,
duplicated or moved, the file cut short.
"""

from __future__ import annotations

import re
import warnings
from pathlib import Path

import torch
from hypothesis import HealthCheck, example, given, settings, strategies as st

import torchpt
from torchpt.errors import TorchptError
from torchpt.io.loaders import load_scene

DATA = Path(__file__).resolve().parents[1] / "data"
BUILTIN = Path(torchpt.__file__).resolve().parent / "io" / "builtin"

# Small images, so that every scene that loads is also rendered.
BASES = {
    "tiny.txt": (DATA / "tiny.txt").read_text().replace("RES 64 48", "RES 8 6"),
    "tiny.yaml": (DATA / "tiny.yaml").read_text().replace("[64, 48]", "[8, 6]"),
    "cornell-spheres.yaml": (BUILTIN / "cornell-spheres.yaml").read_text().replace("[384, 384]", "[8, 8]"),
}
NUMBERS = ["nan", "inf", "-inf", "-1", "0", "-0", "1e40", "1e-40", "1e308", "-1e308", "2", "1e5", "0.999999",
           "1.0000001", "-0.5", "1e-8", "3.5", "7", ".5e1", "1_0", "0x10", ".nan", ".inf", "-.inf", "1.0e+40"]
TOKENS = NUMBERS + ["abc", "", "[", "]", "{", "}", ":", "- ", "null", "true", "[1, 2]", "[nan, 0, 0]",
                    "MATERIAL", "OBJECT", "CAMERA", "cube", "sphere", "mesh", "'x'"]
_NUMBER = re.compile(r"(?<![\w.])-?\d*\.?\d+(e-?\d+)?(?![\w.])")


@st.composite
def corrupted(draw):
    name = draw(st.sampled_from(sorted(BASES)))
    lines = BASES[name].splitlines()
    for _ in range(draw(st.integers(1, 3))):
        if not lines:
            break
        op = draw(st.sampled_from(["number", "number", "number", "token", "delete", "duplicate", "move", "cut"]))
        i = draw(st.integers(0, len(lines) - 1))
        numbers = [(a, m.span()) for a, line in enumerate(lines) for m in _NUMBER.finditer(line)]
        if op == "number" and numbers:
            a, (b, c) = draw(st.sampled_from(numbers))
            lines[a] = lines[a][:b] + draw(st.sampled_from(NUMBERS)) + lines[a][c:]
        elif op == "token":
            toks = lines[i].split(" ")
            toks[draw(st.integers(0, len(toks) - 1))] = draw(st.sampled_from(TOKENS))
            lines[i] = " ".join(toks)
        elif op == "delete":
            del lines[i]
        elif op == "duplicate":
            lines.insert(i, lines[draw(st.integers(0, len(lines) - 1))])
        elif op == "move":
            j = draw(st.integers(0, len(lines) - 1))
            lines[i], lines[j] = lines[j], lines[i]
        else:
            lines = lines[:i]
    return name, "\n".join(lines) + "\n"


# derandomize: the same examples on every run, so CI cannot pass or fail by luck; the
# @example's are corruptions that once got through (a value that fits float64 but not
# the float32 scene: inf emission, an inf sphere radius).
@settings(max_examples=200, deadline=None, derandomize=True,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(case=corrupted())
@example(case=("tiny.txt", BASES["tiny.txt"].replace("RGB 1 1 1", "RGB 1.0e+40 1 1")))
@example(case=("tiny.txt", BASES["tiny.txt"].replace("SCALE 1 1 1", "SCALE 1 1 -1e308")))
@example(case=("tiny.yaml", BASES["tiny.yaml"].replace("emission: [5, 5, 5]", "emission: [5, 1.0e+40, 5]")))
def test_corrupted_scene_loads_and_renders_finite_or_names_the_file(tmp_path, case):
    name, text = case
    path = tmp_path / name
    path.write_text(text)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # a warning (a degenerate triangle, say) is a fine outcome
        try:
            scene = load_scene(path)
        except TorchptError as e:
            assert str(path) in str(e), f"the error does not name the file: {e}"
            return
        result = torchpt.render(scene, spp=1, settings={"max_depth": 3})
    assert torch.isfinite(result.color).all(), f"non-finite pixels from:\n{text}"
    assert (result.color >= 0).all()
