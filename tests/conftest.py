"""Test-wide settings and fixtures: XLA:CPU settings that compile fast (older loop emitters, LLVM
level 1), a persistent XLA compilation cache shared with the CLI subprocesses (and between test
files: a program compiled once is loaded from it afterwards), a model checkpoint made by init +
save for the tests that need one but no training, and the one compiled adaptation step of the
actual network that the plumbing tests share."""

import os
import tempfile
from pathlib import Path
from types import SimpleNamespace

# The tests compile a few hundred programs, most of them small, and compiling is most of their
# time. Two XLA:CPU settings make that cheaper: its older loop emitters (faster to compile the
# tests' small programs than its default fusion emitters) and LLVM's optimisation level 1 for the
# generated kernels instead of XLA's 3 (faster to compile the tiny adaptation step, and no slower
# to run; both flags on the full step: benchmarks/README.md, "XLA:CPU flags"). Level 0 would
# compile faster still but, with the older emitters, miscompiles (test_image_ops' identity warp
# comes out zero on a row). Set before jax starts its backend, and inherited by the CLI and
# benchmark subprocesses.
# CODEPS_TEST_XLA_DEFAULTS=1 runs the tests with XLA's own defaults, as a user's program runs.
FAST_COMPILE_FLAGS = ("--xla_cpu_use_fusion_emitters=false", "--xla_backend_optimization_level=1")
if os.environ.get("CODEPS_TEST_XLA_DEFAULTS") != "1":
    _flags = os.environ.get("XLA_FLAGS", "")
    os.environ["XLA_FLAGS"] = " ".join(filter(None, [_flags, *(
        f for f in FAST_COMPILE_FLAGS if f.split("=")[0] not in _flags)]))

import jax  # noqa: E402
import pytest  # noqa: E402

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
    from codeps_jax.config import load_config
    from codeps_jax.files.checkpoint import architecture_of, save_model
    from codeps_jax.jobs.pretrain import build_net, initial_variables

    config = load_config(TINY)
    return save_model(tmp_path_factory.mktemp("untrained") / "model", initial_variables(config),
                      architecture_of(build_net(config)))


@pytest.fixture(scope="session")
def adapt_step_tiny() -> SimpleNamespace:
    """The one real adaptation step of the default test run, shared by every test that needs a
    step of the actual network (plumbing: compile-once, frozen modules, EMA, gate, NaN guard,
    pose passes). Compiling an adaptation step is among the costliest things a test does whatever
    the network's size (the losses, warps, mixes and post-processing dominate), so tests of other
    options build their own step on a stand-in network or are marked slow.

    The test-only network (TEST_DEPTH encoders), EMA alpha 0.9, post-processing top_k 16; it
    compiles once for the batch shapes it is called with (tests/test_steps.py's `make_batch`).

    Attributes: net, variables (init with key 0 at 32x64), tx (Adam 1e-3), static (the step's
    adapt/loss/post configs), step (jitted), fresh() (a new TrainState: key 1, motion window 4),
    traces (one entry per trace of the step: a second trace is a recompile).
    """
    import jax.numpy as jnp

    from codeps_jax.config import AdaptConfig, EmaConfig, EvalConfig, LossesConfig
    from codeps_jax.method import adaptation
    from codeps_jax.method.state import create_train_state, make_optimizer
    from codeps_jax.models.codeps import CoDEPSNet
    from codeps_jax.models.resnet import TEST_DEPTH

    net = CoDEPSNet(encoder_depth=TEST_DEPTH, pose_encoder_depth=TEST_DEPTH)
    variables = net.init(jax.random.PRNGKey(0), (32, 64))
    tx = make_optimizer(1e-3)
    adapt = AdaptConfig(ema=EmaConfig(alpha=0.9))
    static = {"adapt": adapt, "loss": LossesConfig(), "post": EvalConfig(top_k=16)}
    traces = []

    def counted(state, batch):
        traces.append(1)  # runs once per trace, never when the compiled step is reused
        return adaptation.adapt_step(state, batch, net=net, tx=tx, **static)

    def fresh():
        return create_train_state(jax.tree.map(jnp.copy, variables), tx=tx,
                                  trainable=adapt.trainable.modules(), key=jax.random.PRNGKey(1),
                                  motion_window=4)

    return SimpleNamespace(net=net, variables=variables, tx=tx, static=static,
                           step=jax.jit(counted), fresh=fresh, traces=traces)
