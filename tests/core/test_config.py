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
    assert str(e.value) == f"{p}:3:9: invalid YAML: mapping values are not allowed in this context"
    assert main(["render", "--config", str(p), "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert err == f"torchpt: error: {p}:3:9: invalid YAML: mapping values are not allowed in this context\n"


def test_unclosed_yaml_says_where_it_started(tmp_path):
    p = tmp_path / "open.yaml"
    p.write_text("render:\n  spp: [1\n")
    with pytest.raises(ConfigError) as e:
        load_render_config(p)
    msg = str(e.value)
    assert msg.startswith(f"{p}:3:1: invalid YAML: ") and "started on line 2, column 8" in msg
    assert "\n" not in msg and "<unicode string>" not in msg


@pytest.mark.parametrize("value, why", [
    ("0x3", "width and height must be positive"),      # YAML 1.1 would read 0x3 as hexadecimal 3
    ("0x32", "width and height must be positive"),
    ("-4x4", "width and height must be positive"),
    ("32", "expected WxH"),
    ("32x16x2", "a width and a height"),
    ("axb", "expected WxH"),
    ("[1.5, 2]", "expected WxH"),
])
def test_bad_resolution_names_key_value_and_reason(value, why):
    with pytest.raises(ConfigError) as e:
        apply_override(RenderConfig(), f"resolution={value}")
    msg = str(e.value)
    assert msg.startswith("resolution: invalid value ") and why in msg
    assert value in msg  # the whole value as given


def test_bad_resolution_in_a_config_file(tmp_path):
    p = tmp_path / "c.yaml"
    p.write_text("resolution: 0x3\n")
    with pytest.raises(ConfigError, match=r"c\.yaml:1: resolution: invalid value '0x3': width and height must be "
                                          "positive"):
        load_render_config(p)


@pytest.mark.parametrize("value, expected", [("32x16", (32, 16)), ("8X4", (8, 4)), ("[8, 4]", (8, 4))])
def test_good_resolution(value, expected):
    cfg = RenderConfig()
    apply_override(cfg, f"resolution={value}")
    assert cfg.resolution == expected


def test_integers_are_decimal():
    cfg = RenderConfig()
    with pytest.raises(ConfigError, match=r"render\.spp: invalid value '0x10'"):
        apply_override(cfg, "render.spp=0x10")
    apply_override(cfg, "render.spp=16")
    apply_override(cfg, "render.seed=-3")
    assert cfg.render.spp == 16 and cfg.render.seed == -3



@pytest.mark.parametrize("override, words", [
    ("scene=[8, 8]", r"scene: invalid value \[8, 8\] \(expected str\)"),
    ("scene=true", r"scene: invalid value True"),
    ("output.out={}", r"output\.out: invalid value \{\}"),
    ("render.integrator=[nee]", r"render\.integrator: invalid value \['nee'\]"),
])
def test_text_settings_reject_lists_mappings_and_booleans(override, words):
    with pytest.raises(ConfigError, match=words):
        apply_override(RenderConfig(), override)


def test_a_number_where_text_belongs_keeps_its_text():
    cfg = RenderConfig()
    apply_override(cfg, "output.name=2024")
    assert cfg.output.name == "2024"


@pytest.mark.parametrize("seed", [-1, 2**32, 10**40, 1.5, True])
def test_seed_outside_32_bits_is_an_error(seed):
    from torchpt.config import RenderSettings

    with pytest.raises(ConfigError, match=r"seed must be an integer in \[0, 2\*\*32\)"):
        RenderSettings(seed=seed).validate()
    RenderSettings(seed=2**32 - 1).validate()

def test_override_with_malformed_yaml_is_a_config_error():
    with pytest.raises(ConfigError, match=r"override 'render\.spp=\[1': invalid YAML"):
        apply_override(RenderConfig(), "render.spp=[1")


def test_yes_and_no_stay_text_where_text_belongs_and_switch_booleans():
    cfg = RenderConfig()
    apply_override(cfg, "output.name=no")
    assert cfg.output.name == "no"
    apply_override(cfg, "render.compact=no")
    assert cfg.render.compact is False
    apply_override(cfg, "render.compact=true")
    assert cfg.render.compact is True


@pytest.mark.parametrize("assignment", ["render.spp=true", "render.batch_spp=false", "render.seed=true",
                                        "output.exposure=true"])
def test_a_boolean_is_not_a_number(assignment):
    key = assignment.split("=")[0]
    with pytest.raises(ConfigError, match=rf"^{key}: invalid value (True|False) "):
        apply_override(RenderConfig(), assignment)


def test_a_boolean_spp_in_a_config_file_names_the_file(tmp_path):
    p = tmp_path / "c.yaml"
    p.write_text("render:\n  spp: true\n")
    with pytest.raises(ConfigError, match=r"c\.yaml:2: render\.spp: invalid value True"):
        load_render_config(p)


@pytest.mark.parametrize("spp", ["1.0e+40", "4294967297"])
def test_spp_past_the_sample_streams_range_names_the_file(tmp_path, spp):
    # Sample 2**32 would repeat sample 0's random numbers, and 1e40 would never end.
    p = tmp_path / "c.yaml"
    p.write_text(f"render:\n  spp: {spp}\n")
    with pytest.raises(ConfigError, match=r"c\.yaml:2: render: spp must lie in \[1, 2\*\*32\]"):
        load_render_config(p)


def test_a_key_given_twice_names_both_lines(tmp_path):
    # YAML keeps the last silently: the first block's spp and depth would be dropped.
    p = tmp_path / "c.yaml"
    p.write_text("render:\n  spp: 1\n  max_depth: 2\nrender:\n  seed: 3\n")
    with pytest.raises(ConfigError, match=r"c\.yaml:4:1: invalid YAML: duplicate key 'render' \(first on line 1\)"):
        load_render_config(p)
    p.write_text("render: {spp: 1, spp: 2}\n")
    with pytest.raises(ConfigError, match=r"c\.yaml:1:\d+: invalid YAML: duplicate key 'spp'"):
        load_render_config(p)
    p.write_text("base: &b {spp: 4}\nrender:\n  <<: *b\n  spp: 2\n")  # a merge may be overridden
    with pytest.raises(ConfigError, match="unknown key 'base'"):
        load_render_config(p)


def test_a_section_that_is_not_a_mapping_is_named_plainly():
    with pytest.raises(ConfigError) as e:
        apply_override(RenderConfig(), "render=3")
    assert str(e.value) == "render: expected a mapping, got int"


def test_set_denoise_key_keeps_the_config_files_other_denoiser_settings(tmp_path):
    p = tmp_path / "c.yaml"
    p.write_text("denoise:\n  levels: 3\n  phi_color: 2.0\n")
    cfg = load_render_config(p)
    apply_override(cfg, "denoise.phi_color=8")
    assert cfg.denoise == {"levels": 3, "phi_color": 8}
    apply_override(cfg, "denoise=true")  # on, as it was: the settings stay
    assert cfg.denoise == {"levels": 3, "phi_color": 8}
    apply_override(cfg, "denoise=false")
    assert cfg.denoise is None


@pytest.mark.parametrize("text, expected", [("no", False), ("off", False), ("yes", True), ("false", False)])
def test_denoiser_switches_read_yes_and_no_as_the_render_switches_do(text, expected):
    from torchpt.api import denoise_settings

    cfg = RenderConfig()
    apply_override(cfg, f"denoise.demodulate_albedo={text}")
    apply_override(cfg, f"denoise.use_variance={text}")
    ds = denoise_settings(cfg.denoise)
    assert ds.demodulate_albedo is expected and ds.use_variance is expected


def test_a_denoiser_switch_that_is_not_a_boolean_is_an_error(tmp_path, capsys):
    from torchpt.denoise import DenoiseSettings

    with pytest.raises(ConfigError, match=r"denoise\.use_variance must be true or false, got 'no'"):
        DenoiseSettings(use_variance="no")
    code = main(["render", "--set", "denoise.use_variance=maybe", "--out", str(tmp_path / "out"), "--no-progress"])
    assert code == 2
    assert capsys.readouterr().err == "torchpt: error: denoise.use_variance: invalid value 'maybe' (expected bool)\n"
    assert not (tmp_path / "out" / "cornell.exr").exists()


def test_a_scene_file_given_as_config_says_it_is_a_scene(tmp_path):
    p = tmp_path / "room.yaml"
    p.write_text("name: room\ncamera: {eye: [0, 0, 5]}\nobjects: []\n")
    with pytest.raises(ConfigError, match=r"room\.yaml:1: unknown key 'name'.*looks like a scene file: "
                                          r"render it as `torchpt render .*room\.yaml`"):
        load_render_config(p)
    q = tmp_path / "typo.yaml"
    q.write_text("rendr: {spp: 2}\n")
    with pytest.raises(ConfigError) as e:
        load_render_config(q)
    assert "scene file" not in str(e.value)


def test_an_out_of_range_value_in_a_config_file_names_the_file(tmp_path):
    p = tmp_path / "deep.yaml"
    p.write_text("render:\n  max_depth: 0\n")
    with pytest.raises(ConfigError, match=r"deep\.yaml:2: render: max_depth must be >= 1, got 0"):
        load_render_config(p)


def test_tracer_options_come_from_yaml_and_set_with_strict_keys(tmp_path):
    from torchpt.options import TracerOptions

    p = tmp_path / "tuned.yaml"
    p.write_text("render:\n  tracer:\n    bvh_width: 4\n    masked_shadows: true\n")
    cfg = load_render_config(p)
    assert cfg.render.tracer == TracerOptions(bvh_width=4, masked_shadows=True)
    apply_override(cfg, "render.tracer.triton_block=64")
    apply_override(cfg, "render.tracer.compile_dynamic=null")
    assert cfg.render.tracer == TracerOptions(bvh_width=4, masked_shadows=True, triton_block=64, compile_dynamic=None)
    with pytest.raises(ConfigError, match="unknown key 'render.tracer.width'; known: bvh_width, bytes_per_path, compile_dynamic"):
        apply_override(cfg, "render.tracer.width=4")
    with pytest.raises(ConfigError, match=r"render.tracer.bvh_width: invalid value 'wide'"):
        apply_override(cfg, "render.tracer.bvh_width=wide")
    with pytest.raises(ConfigError, match="tracer.triton_block must be a power of two .* got 48"):
        apply_override(cfg, "render.tracer.triton_block=48")
    with pytest.raises(ConfigError, match="tracer.bvh_width must be an integer >= 2, got 1"):
        TracerOptions(bvh_width=1)
    assert cfg.render.tracer.triton_block == 64  # a refused value leaves the options as they were
