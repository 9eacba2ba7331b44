"""Render configs and --set overrides: bad input is a one-line ConfigError naming file, key and value."""

import pytest

from torchpt.cli import main
from torchpt.config import RenderConfig, apply_override, load_render_config
from torchpt.errors import ConfigError


def test_malformed_yaml_names_file_line_and_column(tmp_path, capsys):
    p = tmp_path / "bad.yaml"
    p.write_text("scene: cornell\nrender:\n  spp: 4: 5\n")
    with pytest.raises(ConfigError) as e:
        load_render_config(p)
    assert str(e.value) == f"{p}:3:9: invalid YAML: mapping values are not allowed here"
    assert main(["render", "--config", str(p), "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert err == f"torchpt: error: {p}:3:9: invalid YAML: mapping values are not allowed here\n"


def test_unclosed_yaml_says_where_it_started(tmp_path):
    p = tmp_path / "open.yaml"
    p.write_text("render:\n  spp: [1\n")
    with pytest.raises(ConfigError) as e:
        load_render_config(p)
    msg = str(e.value)
    assert msg.startswith(f"{p}:3:1: invalid YAML: ") and "started on line 2, column 8" in msg
    assert "\n" not in msg and "<unicode string>" not in msg


def test_override_with_malformed_yaml_is_a_config_error():
    with pytest.raises(ConfigError, match=r"override 'render\.spp=\[1': invalid YAML"):
        apply_override(RenderConfig(), "render.spp=[1")
