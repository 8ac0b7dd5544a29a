"""codeps_jax.runtime.program_cache: a stored program runs what the traced step runs, without tracing it;
what the key holds; damaged or unexportable programs fall back to tracing."""

import dataclasses
import logging
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import optax

from codeps_jax.runtime import compiled, program_cache
from codeps_jax.runtime.conv import conv_implementation


@dataclasses.dataclass(eq=False)
class _Step:
    """A stand-in update step with the real one's contract: (state, batch) -> (new state of the
    same tree, outputs); the state holds optax's Adam state (namedtuples) and a key."""

    traces: list = dataclasses.field(default_factory=list)

    def __call__(self, state, batch):
        self.traces.append(1)  # runs once per trace
        tx = optax.adam(1e-2)

        def loss(p):
            y = jnp.tanh(batch["x"] @ p["w"] + p["b"])
            return jnp.mean((y - batch["y"]) ** 2)

        value, grads = jax.value_and_grad(loss)(state["params"])
        updates, opt = tx.update(grads, state["opt"], state["params"])
        key, sub = jax.random.split(state["key"])
        new = {"params": optax.apply_updates(state["params"], updates), "opt": opt, "key": key,
               "step": state["step"] + 1}
        return new, {"loss": value, "noise": jax.random.normal(sub, (3,)),
                     "pair": (value * 2, [batch["x"].sum()])}


def _state(seed=0):
    rng = np.random.default_rng(seed)
    params = {"w": jnp.asarray(rng.normal(size=(4, 2)), jnp.float32), "b": jnp.zeros(2)}
    return {"params": params, "opt": optax.adam(1e-2).init(params), "key": jax.random.key(seed),
            "step": jnp.zeros((), jnp.int32)}


def _batch(n=5, seed=1):
    rng = np.random.default_rng(seed)
    return {"x": jnp.asarray(rng.normal(size=(n, 4)), jnp.float32),
            "y": jnp.asarray(rng.normal(size=(n, 2)), jnp.float32)}


def _copy(tree):
    return jax.tree.map(jnp.copy, tree)


def _assert_same(a, b):
    assert jax.tree.structure(a) == jax.tree.structure(b)
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
        if jnp.issubdtype(x.dtype, jax.dtypes.prng_key):
            x, y = jax.random.key_data(x), jax.random.key_data(y)
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def test_a_stored_program_runs_the_step_without_tracing_it(tmp_path, caplog):
    """As the online loop runs it (compiled ahead from shapes, then called with a fresh state and
    host batches): the first start traces the step once and stores it, the second (a new
    step, the same folder) loads it and never traces; both give the plain jitted step's
    values over three steps, consume the donated state, and compile nothing after the compile
    ahead (the arguments' placement changes from the first call to the next)."""
    plain = jax.jit(_Step())
    expected = [(_copy(_state()), None)]
    for _ in range(3):
        expected.append(plain(expected[-1][0], _batch()))
    shapes = jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype), (_state(), _batch()))

    for start, loaded in ((1, False), (2, True)):
        fn = _Step()
        step = compiled.Step(fn, donate=True, program=("stand-in", tmp_path))
        step.compile_ahead(*shapes)
        state = _copy(_state())
        caplog.clear()
        with jax.log_compiles(), caplog.at_level(logging.WARNING):
            for k in range(3):
                given = state
                state, out = step(state, jax.tree.map(np.asarray, _batch()))
                _assert_same(state, expected[k + 1][0])
                _assert_same(out, expected[k + 1][1])
                assert jax.tree.leaves(given)[0].is_deleted()
        assert "jit(call)" not in caplog.text, caplog.text
        assert step.loaded is loaded and len(fn.traces) == (0 if loaded else 1), start
    assert len(list(tmp_path.glob("*.jaxexport"))) == 1


def test_the_key_holds_the_description_the_shapes_and_the_convolution_lowering():
    args = (_state(), _batch())
    key = program_cache.program_key("stand-in", args)
    assert key == program_cache.program_key("stand-in", (_state(seed=3), _batch(seed=4)))
    assert key != program_cache.program_key("stand-in, other config", args)
    assert key != program_cache.program_key("stand-in", (_state(), _batch(n=6)))
    assert key != program_cache.program_key(
        "stand-in", (_state(), {**_batch(), "x": _batch()["x"].astype(jnp.float16)}))
    with conv_implementation("xla"):
        assert key != program_cache.program_key("stand-in", args)


def test_the_fingerprint_follows_every_source_file(tmp_path, monkeypatch):
    (tmp_path / "sub").mkdir()
    (tmp_path / "a.py").write_text("x = 1\n")
    (tmp_path / "sub" / "b.py").write_text("y = 2\n")
    monkeypatch.setattr(program_cache, "_PACKAGE", tmp_path)
    program_cache.code_fingerprint.cache_clear()
    try:
        first = program_cache.code_fingerprint()
        (tmp_path / "sub" / "b.py").write_text("y = 3\n")
        program_cache.code_fingerprint.cache_clear()
        assert program_cache.code_fingerprint() != first
        (tmp_path / "sub" / "b.py").write_text("y = 2\n")
        program_cache.code_fingerprint.cache_clear()
        assert program_cache.code_fingerprint() == first
    finally:
        program_cache.code_fingerprint.cache_clear()


def test_a_damaged_program_is_reported_and_traced_again(tmp_path, caplog):
    program_cache.CachedStep(jax.jit(_Step()), "stand-in", tmp_path, donate=False)(
        _state(), _batch())
    (path,) = tmp_path.glob("*.jaxexport")
    path.write_bytes(path.read_bytes()[:100])
    fn = _Step()
    step = program_cache.CachedStep(jax.jit(fn), "stand-in", tmp_path, donate=False)
    with caplog.at_level(logging.WARNING, logger="codeps_jax"):
        state, out = step(_state(), _batch())
    assert str(path) in caplog.text and "unreadable" in caplog.text
    assert step.loaded is False and len(fn.traces) == 1
    _assert_same((state, out), jax.jit(_Step())(_state(), _batch()))
    assert program_cache.CachedStep(jax.jit(_Step()), "stand-in", tmp_path, donate=False)._load(
        path.stem) is not None  # rewritten whole


def test_a_step_that_cannot_be_exported_runs_itself(tmp_path, caplog):
    def with_callback(state, batch):
        new, out = _Step()(state, batch)
        jax.debug.callback(lambda v: None, out["loss"])  # host callbacks do not serialize
        return new, out

    step = program_cache.CachedStep(jax.jit(with_callback), "with a callback", tmp_path,
                                    donate=False)
    with caplog.at_level(logging.WARNING, logger="codeps_jax"):
        state, out = step(_state(), _batch())
    assert "cannot be exported" in caplog.text and step.loaded is None
    assert not list(tmp_path.glob("*.jaxexport"))
    _assert_same((state, out), jax.jit(_Step())(_state(), _batch()))


def test_the_folder_is_inside_the_compilation_cache_and_absent_without_it():
    cache = jax.config.jax_compilation_cache_dir  # tests/conftest.py sets one
    assert program_cache.default_folder() == Path(cache) / program_cache.FOLDER
    jax.config.update("jax_enable_compilation_cache", False)
    try:
        assert program_cache.default_folder() is None
    finally:
        jax.config.update("jax_enable_compilation_cache", True)


def test_a_stored_prediction_gives_the_jitted_predictions_values_without_tracing(tmp_path,
                                                                                   caplog):
    """`compiled.with_stored_program` on the online frame prediction of the test network: the
    first start traces and stores it, the second loads it and does not trace; both return what
    the plain jitted prediction returns, bit for bit (the same tree, dtypes and values)."""
    from codeps_jax.config import EvalConfig
    from codeps_jax.method.prediction import make_frame_predict
    from codeps_jax.models.codeps import CoDEPSNet
    from codeps_jax.models.resnet import TEST_DEPTH

    net = CoDEPSNet(encoder_depth=TEST_DEPTH, pose_encoder_depth=TEST_DEPTH)
    variables = net.init(jax.random.PRNGKey(0), (32, 64))
    post = EvalConfig(top_k=16)
    triplet = np.random.default_rng(0).integers(0, 256, (3, 32, 64, 3), dtype=np.uint8)
    args = (variables["params"], variables["batch_stats"], triplet)
    expected = jax.device_get(make_frame_predict(net, post)(*args))
    for loaded in (False, True):
        traces = []
        jitted = make_frame_predict(net, post)

        @jax.jit
        def counted(*xs):
            traces.append(1)  # runs once per trace
            return jitted(*xs)

        predict = compiled.with_stored_program(counted, f"frame_predict {net!r}", tmp_path,
                                               name="prediction")
        caplog.clear()
        with caplog.at_level(logging.INFO, logger="codeps_jax"):
            out = jax.device_get(predict(*args))
        _assert_same(out, expected)
        assert predict.loaded is loaded and len(traces) == (0 if loaded else 1)
        assert ("prediction loaded from" in caplog.text) is loaded, caplog.text
    assert len(list(tmp_path.glob("*.jaxexport"))) == 1


def test_without_a_folder_or_a_lowerable_function_the_function_runs_as_it_is(tmp_path):
    jitted = jax.jit(lambda x: {"y": x + 1})
    assert compiled.with_stored_program(jitted, "plus one", None, name="p") is jitted
    stand_in = lambda x: {"y": x + 1}  # noqa: E731 (a test's fake prediction: no `lower`)
    assert compiled.with_stored_program(stand_in, "plus one", tmp_path, name="p") is stand_in
    assert not list(tmp_path.iterdir())


def test_a_program_lowered_from_uncommitted_arrays_runs_without_another_compile(tmp_path,
                                                                                caplog):
    """`lower(arrays).compile()` compiles the program its call then runs: the call commits its
    arguments to the device, and the lowering places them the same way (it compiled a second
    program, for uncommitted arguments, before)."""
    args = (_state(), _batch())  # uncommitted arrays, as jnp makes them
    assert not jax.tree.leaves(args)[0].committed
    predict = compiled.with_stored_program(jax.jit(lambda s, b: {"y": b["x"] @ s["params"]["w"]}),
                                           "product", tmp_path, name="product")
    predict.lower(*args).compile()
    caplog.clear()
    with jax.log_compiles(), caplog.at_level(logging.WARNING):
        out = predict(*args)
    assert "jit(call)" not in caplog.text, caplog.text
    np.testing.assert_allclose(out["y"], args[1]["x"] @ args[0]["params"]["w"], rtol=1e-6)
