"""Config loading: every shipped YAML loads, unknown keys and bad types name the key, overrides work."""

from pathlib import Path

import pytest

from codeps_jax.config import Config, ConfigError, dump_config, from_dict, load_config
from codeps_jax.jobs.demo import packaged_config

ROOT = Path(__file__).resolve().parent.parent
CONFIGS = sorted(ROOT.joinpath("configs").rglob("*.yaml"))
EXPERIMENTS = sorted(ROOT.joinpath("experiments", "configs").glob("*.yaml"))


def test_configs_are_shipped():
    names = {p.name for p in CONFIGS}
    assert {"synthetic_tiny.yaml", "synthetic_demo.yaml", "cityscapes_pretrain.yaml",
            "cityscapes_to_kitti360.yaml", "cityscapes_to_semkitti.yaml",
            "cityscapes_kitti360_semkitti.yaml", "only_source.yaml"} <= names
    assert packaged_config("synthetic_demo.yaml").is_file()
    # the study's configs live in experiments/, not in the package
    assert {"synthetic_kitti_32.yaml", "ground_truth_mixing.yaml"} <= {p.name for p in EXPERIMENTS}
    assert not names & {p.name for p in EXPERIMENTS}


@pytest.mark.parametrize("path", CONFIGS + EXPERIMENTS, ids=lambda p: p.stem)
def test_every_config_loads_and_round_trips(path):
    config = load_config(path)
    assert isinstance(config, Config)
    import yaml
    assert from_dict(yaml.safe_load(dump_config(config))) == config


def test_paper_defaults_match_design():
    c = load_config(Path("configs/cityscapes_to_kitti360.yaml"))
    assert c.replay_buffer.source_size == c.replay_buffer.target_size == 300
    assert c.replay_buffer.temperature == 0.01 and c.replay_buffer.similarity_threshold == 0.95
    assert (c.adapt.batch.target_replay, c.adapt.batch.source_replay,
            c.adapt.batch.mixed) == (2, 2, 2)
    assert c.adapt.ema.alpha == 0.99 and c.adapt.mixing.num_cells == 2
    assert not c.adapt.trainable.encoder and not c.adapt.trainable.instance_head
    assert (c.target.height, c.target.width) == (384, 1408)
    # the base file's values survive, the child's override them
    assert c.source.kind == "cityscapes" and c.method == "codeps"


@pytest.mark.parametrize("data, key", [
    ({"adapt": {"emma": 1}}, "adapt.emma"),
    ({"adapt": {"ema": {"alpha": "high"}}}, "adapt.ema.alpha"),
    ({"model": {"encoder_depth": 19}}, "model.encoder_depth"),
    ({"replay_buffer": {"target_sampling": "fifo"}}, "replay_buffer.target_sampling"),
    ({"adapt": {"trainable": {"encoder": 1}}}, "adapt.trainable.encoder"),
    ({"target": {"intrinsics": [1, 2, 3]}}, "target.intrinsics"),
    ({"adapt": {"mixing": {"confidence_threshold": 1.5}}}, "adapt.mixing.confidence_threshold"),
    ({"pretrain": {"loss_weights": {"depth_supervised": -1}}}, "pretrain.loss_weights.depth_supervised"),
    ({"pretrain": {"loss_weights": {"pose_supervised": -0.5}}}, "pretrain.loss_weights.pose_supervised"),
    ({"pretrain": {"supervised_steps": -3}}, "pretrain.supervised_steps"),
])
def test_bad_values_name_the_key(data, key):
    with pytest.raises(ConfigError, match=key.replace(".", r"\.")):
        from_dict(data)


def test_overrides_are_typed_and_checked():
    c = from_dict({}, ["adapt.ema.alpha=0.9", "target.intrinsics=[1, 2, 3, 4]",
                       "adapt.updates=false"])
    assert c.adapt.ema.alpha == 0.9 and c.target.intrinsics == (1.0, 2.0, 3.0, 4.0)
    assert c.adapt.updates is False
    with pytest.raises(ConfigError, match="adapt.nope"):
        from_dict({}, ["adapt.nope=1"])
    with pytest.raises(ConfigError, match="KEY=VALUE"):
        from_dict({}, ["adapt.ema.alpha"])


def test_missing_and_malformed_files(tmp_path):
    with pytest.raises(ConfigError, match="does not exist"):
        load_config(tmp_path / "nope.yaml")
    bad = tmp_path / "bad.yaml"
    bad.write_text("adapt:\n  lr: [1, 2\n  x: 3\n")
    with pytest.raises(ConfigError, match="not valid YAML") as err:
        load_config(bad)
    # one line, naming the file, the line and the column (PyYAML's message spans several)
    message = str(err.value)
    assert "\n" not in message and str(bad) in message and "line 3, column 4" in message
    with pytest.raises(ConfigError, match="cannot parse value") as err:
        from_dict({}, ["adapt.lr=[1"])
    assert "\n" not in str(err.value) and "line 1, column 3" in str(err.value)
    loop = tmp_path / "loop.yaml"
    loop.write_text("base: loop.yaml\n")
    with pytest.raises(ConfigError, match="includes itself"):
        load_config(loop)


# Every option that restores one of the release's behaviours (docs/differences.md), with the
# release's value; and the options beyond the release, whose defaults must be the release's.
RELEASE_OPTIONS = {
    "losses.semantic_loss.on_probabilities": True,
    "losses.photometric.on_normalized": True,
    "losses.instance_loss.weighted": False,
    "adapt.mixing.exact_cells": False,
    "adapt.mixing.ignore_out_of_view": False,
    "eval.panoptic_ground_truth": "release",
}
RELEASE_DEFAULTS = {
    "losses.photometric.downscale": "bilinear",
    "losses.photometric.jittered_targets": True,
    "adapt.match_triplets_jointly": False,
    "adapt.mixing.confidence_threshold": 0.0,
    "adapt.mixing.histogram_matching": True,
    "adapt.histogram_matching": True,
}


def _value(config, dotted):
    for part in dotted.split("."):
        config = getattr(config, part)
    return config


def test_official_weights_config_restores_every_release_behaviour():
    official = load_config(ROOT / "configs" / "official_weights.yaml")
    default = load_config(None)
    for key, release in RELEASE_OPTIONS.items():
        assert _value(official, key) == release, key
        assert _value(default, key) != release, key  # a difference that the page documents
    for key, release in RELEASE_DEFAULTS.items():
        assert _value(official, key) == release, key
        assert _value(default, key) == release, key
    differences = (ROOT / "docs" / "differences.md").read_text()
    for key in {**RELEASE_OPTIONS, **RELEASE_DEFAULTS}:
        assert f"`{key}" in differences, key
