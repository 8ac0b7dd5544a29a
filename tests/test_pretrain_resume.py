"""Resuming a pretraining: a run stopped after k steps and resumed ends as the uninterrupted one."""

import dataclasses
import functools
import json

import jax
import numpy as np
import pytest

from codeps_jax.config import from_dict
from codeps_jax.errors import CheckpointError
from codeps_jax.files.run_state import list_checkpoints
from codeps_jax.runtime import compiled
from codeps_jax.jobs import pretrain
from codeps_jax.models.resnet import TEST_DEPTH

# two warm-start steps then two of the paper's pretraining, each phase its own fresh optimizer
TINY = {"seed": 8, "source": {"kind": "synthetic", "domain": "source", "num_frames": 5,
                              "height": 32, "width": 64, "seed": 0},
        "pretrain": {"batch_size": 2, "lr": 1e-3, "log_every": 1, "checkpoint_every": 1,
                     "supervised_steps": 2, "loss_weights": {"depth_supervised": 1.0}}}


def tiny_config(**pretrain_keys):
    config = from_dict({**TINY, "pretrain": {**TINY["pretrain"], **pretrain_keys}})
    return dataclasses.replace(config, model=dataclasses.replace(
        config.model, encoder_depth=TEST_DEPTH, pose_encoder_depth=TEST_DEPTH))


@pytest.fixture
def run(monkeypatch):
    """pretrain() on the test-only network, whose architecture no model checkpoint accepts: the
    final model is kept in memory instead of written."""
    monkeypatch.setattr(pretrain, "save_model", lambda *a: None)
    monkeypatch.setattr(pretrain, "architecture_of", lambda net: {})

    def go(out, config, **kw):
        return pretrain.pretrain(config, out, show_progress=False, **kw)[1]
    return go


def history(out):
    return json.loads((out / "pretrain_log.json").read_text())["history"]


def assert_same(a, b):
    for (path, x), y in zip(jax.tree_util.tree_flatten_with_path(a)[0],
                            jax.tree_util.tree_leaves(b)):
        assert np.array_equal(np.asarray(x), np.asarray(y)), jax.tree_util.keystr(path)


@pytest.mark.slow  # compiles the real network's warm-start and pretraining steps
def test_resumed_run_equals_uninterrupted(run, tmp_path):
    """One warm-start step then two of the pretraining; stopped after step 1 of the pretraining
    phase (its optimizer state restored) and, with 3 samples (triplets of 5 frames) in batches
    of 2, in the stream's second epoch."""
    config = functools.partial(tiny_config, supervised_steps=1)
    whole = run(tmp_path / "whole", config(steps=3))
    out = tmp_path / "parts"
    run(out, config(steps=2))
    parts = run(out, config(steps=3), resume=True)
    assert_same(whole, parts)
    assert [h["step"] for h in history(out)] == [0, 1, 2]
    assert history(out) == history(tmp_path / "whole")


@pytest.mark.slow
def test_resumed_twice_across_the_phase_switch(run, tmp_path):
    whole = run(tmp_path / "whole", tiny_config(steps=4))
    # stopped mid warm start (step 1), resumed across the phase switch into the middle of the
    # pretraining phase (step 3), then resumed to the end
    out = tmp_path / "parts"
    run(out, tiny_config(steps=1))
    run(out, tiny_config(steps=3), resume=True)
    assert [s for s, _ in list_checkpoints(out / "checkpoints")] == [2, 3]
    parts = run(out, tiny_config(steps=4, checkpoint_every=0), resume=True)
    assert_same(whole, parts)
    assert [h["step"] for h in history(out)] == [0, 1, 2, 3]
    assert history(out) == history(tmp_path / "whole")


def _stand_in_step(net, tx, pretrain_config, loss, devices=None, *, warm_start=False):
    """A pretraining step that leaves the state as it is: what the refusals below read is the
    checkpoint's bookkeeping, not its weights, and the real step's compile would dominate."""
    @jax.jit
    def step(state, batch):
        return state, {"loss": 0.0, "ce": 0.0, "photometric": 0.0}
    return compiled.DataParallelStep(step, shard_batch=lambda batch: batch,
                                     place_state=lambda state: state)


def test_resume_refuses_another_run(run, tmp_path, monkeypatch):
    monkeypatch.setattr(pretrain.pretraining, "make_pretrain_step", _stand_in_step)
    with pytest.raises(CheckpointError, match="no pretraining checkpoint"):
        run(tmp_path, tiny_config(steps=2), resume=True)
    run(tmp_path, tiny_config(steps=2))
    with pytest.raises(CheckpointError, match=r"another pretraining \(differs in config sections "
                                              r"\['pretrain'\]\)"):
        run(tmp_path, tiny_config(steps=3, batch_size=1), resume=True)
    with pytest.raises(CheckpointError, match=r"another pretraining .*\['seed'\]"):
        run(tmp_path, dataclasses.replace(tiny_config(steps=3), seed=4), resume=True)
    with pytest.raises(CheckpointError, match="after step 2 .* pretrain.steps=1 puts that step "
                                              "past the end"):
        run(tmp_path, tiny_config(steps=1), resume=True)
