"""Test-wide settings and fixtures: a persistent XLA compilation cache shared with the CLI
subprocesses (and between test files: a program compiled once is loaded from it afterwards), and a
model checkpoint made by init + save, for the tests that need one but no training."""

import os
import tempfile
from pathlib import Path

import jax
import pytest

_CACHE = os.environ.setdefault("JAX_COMPILATION_CACHE_DIR",
                               os.path.join(tempfile.gettempdir(), "codeps_jax_test_xla_cache"))
jax.config.update("jax_compilation_cache_dir", _CACHE)
jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)

ROOT = Path(__file__).resolve().parent.parent
TINY = ROOT / "configs" / "synthetic_tiny.yaml"


@pytest.fixture(scope="session")
def untrained_checkpoint(tmp_path_factory) -> Path:
    """configs/synthetic_tiny.yaml's network (ResNet-18 encoders) initialised as `pretrain` starts
    and saved as a model checkpoint, untrained: loadable by the CLI with that config, at the cost
    of an init and a save instead of a pretraining run."""
    from codeps_jax.checkpoint import architecture_of, save_model
    from codeps_jax.config import load_config
    from codeps_jax.pretrain import build_net, initial_variables

    config = load_config(TINY)
    return save_model(tmp_path_factory.mktemp("untrained") / "model", initial_variables(config),
                      architecture_of(build_net(config)))
