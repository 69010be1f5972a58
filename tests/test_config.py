"""Rig files: the shipped examples load; every kind of bad input is refused on one line."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest

from rig.app.config import RigConfig, load_rig, parse_rig
from rig.errors import ConfigError

EXAMPLES = Path(__file__).resolve().parent.parent / "rig" / "examples"


@pytest.mark.parametrize("kind", ["sim", "multi-eye", "moving-eye"])
def test_examples_load(kind):
    cfg = load_rig(EXAMPLES / f"{kind}.yaml")
    assert cfg.kind == kind
    if kind == "multi-eye":
        assert list(cfg.cameras) == ["left", "center", "right"]
        assert all(c.fourcc == "MJPG" and c.exposure == 156 for c in cfg.cameras.values())
    if kind == "moving-eye":
        assert cfg.rail.backend == "grbl" and cfg.rail.stops_mm == [0.0, 40.0, 80.0]


def test_no_file_is_the_sim_rig():
    cfg = load_rig(None)
    assert isinstance(cfg, RigConfig) and cfg.kind == "sim" and cfg.name == "built-in sim"
    example = load_rig(EXAMPLES / "sim.yaml")
    assert cfg.finetune == example.finetune  # one source of truth
    assert dataclasses.replace(cfg.sim, seed=0) == dataclasses.replace(example.sim, seed=0)
    assert cfg.sim_seed_drawn and example.sim_seed_drawn  # a fresh seed per run


def _err(data) -> str:
    with pytest.raises(ConfigError) as e:
        parse_rig(data)
    msg = str(e.value)
    assert "\n" not in msg
    return msg


def test_wrong_type_names_key_path():
    msg = _err({"kind": "sim", "cameras": {"center": {"fps": "thirty"}}})
    assert msg == "cameras.center.fps: expected a positive number, got 'thirty'"


def test_out_of_range():
    assert _err({"cameras": {"center": {"fps": 0}}}).startswith("cameras.center.fps: expected a positive number")
    assert "rectify.crop_margin" in _err({"rectify": {"crop_margin": 0.7}})
    assert "cameras.left.buffer_size" in _err({"cameras": {"left": {"buffer_size": 50}}})


def test_live_min_width_is_off_by_default_and_checked():
    assert parse_rig({}).finetune.live.min_width is None
    assert parse_rig({"finetune": {"live": {"min_width": 640}}}).finetune.live.min_width == 640
    assert _err({"finetune": {"live": {"min_width": 8}}}).startswith(
        "finetune.live.min_width: expected ≥ 16 px")


def test_unknown_key_did_you_mean():
    assert _err({"kidn": "sim"}) == "kidn: unknown key (did you mean 'kind'?)"
    assert "rail.stops_mn: unknown key (did you mean 'stops_mm'?)" == _err(
        {"rail": {"stops_mn": [0, 1]}}
    )
    assert "did you mean 'multi-eye'" in _err({"kind": "multieye"})


def test_bool_is_not_a_number_and_vice_versa():
    assert "rail.home_on_start: expected true or false" in _err({"rail": {"home_on_start": 1}})
    assert "rectify.width" in _err({"rectify": {"width": True}})


def test_kind_needs():
    assert "multi-eye rig needs a center camera" in _err({"kind": "multi-eye", "cameras": {"left": {"source": "x"}}})
    assert "cameras.right.source" in _err(
        {"kind": "multi-eye", "cameras": {"center": {"source": "/dev/video0"}, "right": {}}}
    )
    assert "rail:" in _err({"kind": "moving-eye", "cameras": {"center": {"source": "/dev/video0"}}})
    msg = _err(
        {
            "kind": "moving-eye",
            "cameras": {"center": {"source": "/dev/video0"}},
            "rail": {"port": "loop://", "stops_mm": [0, 400], "soft_limits_mm": [0, 300]},
        }
    )
    assert msg.startswith("rail.stops_mm[1]: expected a position within rail.soft_limits_mm")
    assert "cameras.middle: unknown view name" in _err({"cameras": {"middle": {}}})


def test_missing_calibration_file(tmp_path):
    f = tmp_path / "rig.yaml"
    f.write_text("kind: sim\nsim: {output: raw}\ncalibration: nope.yaml\n")
    with pytest.raises(ConfigError, match=r"calibration: file .*nope.yaml' not found; run `rigd calibrate`"):
        load_rig(f)
    (tmp_path / "nope.yaml").write_text("x: 1\n")
    assert load_rig(f).calibration == str(tmp_path / "nope.yaml")  # relative to the rig file


def test_file_errors(tmp_path):
    with pytest.raises(ConfigError, match="not found"):
        load_rig(tmp_path / "absent.yaml")
    with pytest.raises(ConfigError, match="is not a file"):
        load_rig(tmp_path)
    bad = tmp_path / "bad.yaml"
    bad.write_text("kind: sim\ncameras: [unclosed\n")
    with pytest.raises(ConfigError, match=r"malformed YAML") as e:
        load_rig(bad)
    assert "line" in str(e.value) and "\n" not in str(e.value)
    top = tmp_path / "list.yaml"
    top.write_text("- a\n- b\n")
    with pytest.raises(ConfigError, match="rig file: expected a mapping"):
        load_rig(top)


def test_sim_section():
    cfg = parse_rig({"sim": {"n_surfaces": 3, "output": "raw", "raw_width": 320, "raw_height": 240}})
    assert cfg.sim.n_surfaces == 3 and cfg.sim.output == "raw"
    assert "sim.min_depth_m: expected less than max_depth_m" in _err({"sim": {"min_depth_m": 9.0}})
    assert "sim.supersample: expected an integer in [1, 4]" in _err({"sim": {"supersample": 8}})
    assert "sim.views" in _err({"sim": {"views": ["left", "right"]}})


def test_sections_are_the_components_own_configs():
    """One dataclass per concept: the rig file's sections are the components' configs."""
    from calibration.rectify import RectifyConfig
    from capture.sim.config import SimConfig
    from online.finetune import LoopConfig
    from online.multiscopic import LossConfig
    from online.stream import StreamConfig
    from online.trainer import TrainConfig

    cfg = parse_rig({})
    assert type(cfg.sim) is SimConfig and type(cfg.rerun) is StreamConfig
    assert type(cfg.rectify) is RectifyConfig and type(cfg.finetune.loop) is LoopConfig
    assert type(cfg.finetune.train) is TrainConfig and type(cfg.finetune.loss) is LossConfig
    # one default per value: the owner's (fine-tuning's own: BatchNorm frozen)
    assert cfg.finetune.loop == LoopConfig() and cfg.finetune.loss == LossConfig()
    assert cfg.finetune.train.batch == TrainConfig().batch and cfg.finetune.train.freeze_bn


def test_finetune_composes_train_loss_loop():
    cfg = parse_rig({"finetune": {"train": {"batch": 3, "crop": [64, 96]},
                                  "loss": {"mode": "cross", "t_sigma": 2.0, "pyramid": [4]},
                                  "loop": {"checkpoint_every": 7}}})
    f = cfg.finetune
    assert f.train.batch == 3 and f.train.crop == (64, 96) and f.train.freeze_bn
    assert f.train.loss is f.loss and f.loss.mode == "cross" and f.loss.pyramid == (4,)
    assert f.loss.t_sigma == 2.0 and f.loop.checkpoint_every == 7
    # the owners' own checks, under the key path
    assert _err({"finetune": {"train": {"lr": -1.0}}}).startswith("finetune.train:")
    assert _err({"finetune": {"loss": {"mode": "ful"}}}).startswith("finetune.loss:")
    assert "finetune.loop.checkpoint_every: expected a positive integer" in _err(
        {"finetune": {"loop": {"checkpoint_every": 0}}})
    # one place for each value: the loss is finetune.loss, the working size is rectify's
    assert "finetune.train.loss: unknown key here: set finetune.loss" == _err(
        {"finetune": {"train": {"loss": {"mode": "cross"}}}})
    assert _err({"sim": {"width": 320}}).startswith("sim.width: unknown key here: set rectify.width")
    assert "max_steps: unknown key here: the command line's --steps" in _err(
        {"finetune": {"loop": {"max_steps": 3}}})


def test_loader_follows_the_owners_type_hints():
    """A field an owner adds is a file key at once (the rig file copies no fields)."""
    from dataclasses import dataclass

    from rig.configfile import POSITIVE, build, setting

    @dataclass
    class Part:
        weight: float = setting(1.0, POSITIVE)
        mode: str = "a"

    assert build(Part, {"weight": 2, "mode": "b"}, "part") == Part(2.0, "b")
    with pytest.raises(ConfigError, match=r"^part.weight: expected a positive number, got 0$"):
        build(Part, {"weight": 0}, "part")


def test_sim_renders_at_the_working_size():
    from capture.factory import sim_config

    cfg = parse_rig({"rectify": {"width": 320, "height": 240}, "sim": {"raw_width": 480}})
    sim = sim_config(cfg)
    assert (sim.width, sim.height, sim.raw_width) == (320, 240, 480)
