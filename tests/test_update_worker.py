"""The asynchronous mode's update worker on its own: the newest item, publishing, what the
predictions are shown, and a pause between two updates (a save of a state the next update
donates)."""

import threading
import time

import jax
import jax.numpy as jnp
import numpy as np

from codeps_jax.online.asynchronous import UpdateWorker


def _worker(gate=None, started=None, **kw):
    """A worker whose state is the list of items it updated on; each update sets `started`,
    then waits for `gate`."""
    def update(state, item):
        if started is not None:
            started.set()
        if gate is not None:
            assert gate.wait(30)
        return state + [item], {"item": item}
    return UpdateWorker(update, [], **kw).start()


def _until(predicate, timeout=30.0):
    deadline = time.monotonic() + timeout
    while not predicate():
        assert time.monotonic() < deadline, "timed out"
        time.sleep(0.001)


def test_the_predictions_are_shown_what_show_made_of_each_state():
    worker = _worker(show=lambda state: ("shown", len(state)))
    assert worker.shown() == (0, ("shown", 0))  # what `show` made of the initial state
    worker.offer("a")
    _until(lambda: worker.published()[0] == 1)
    assert worker.shown() == (1, ("shown", 1)) and worker.published() == (1, ["a"])
    worker.stop()


def test_a_pause_waits_for_nothing_lets_the_running_update_finish_and_starts_no_other():
    gate, started = threading.Event(), threading.Event()
    worker = _worker(gate, started)
    worker.offer("a")
    assert started.wait(30)  # "a" is running, held at the gate
    worker.pause()  # returns at once
    assert not worker.paused()  # an update still runs
    worker.offer("b")
    gate.set()
    _until(worker.paused)
    assert worker.published() == (1, ["a"])  # "b" waits while paused
    for _ in range(100):
        assert worker.paused() and worker.published()[0] == 1
    worker.resume()
    _until(lambda: worker.published()[0] == 2)
    assert worker.published() == (2, ["a", "b"])
    worker.stop()


def test_stop_ends_a_paused_worker():
    worker = _worker()
    worker.pause()
    worker.offer("a")
    _until(worker.paused)
    worker.stop(timeout=30)
    assert worker.published() == (0, [])


def test_the_initial_state_is_shown_through_show_and_outlives_a_donating_update():
    """A step that donates its state deletes the initial state's buffers at the first update: the
    main thread, predicting meanwhile, must hold what `show` made of it, not the state itself."""
    donate = jax.jit(lambda s: s + 1.0, donate_argnums=0)
    initial = jnp.zeros(3)
    worker = UpdateWorker(lambda s, item: (donate(s), {}), initial, show=jnp.copy).start()
    _, shown = worker.shown()
    worker.offer("a")
    _until(lambda: worker.published()[0] == 1)
    assert initial.is_deleted() and not shown.is_deleted()
    np.testing.assert_array_equal(shown, np.zeros(3))
    np.testing.assert_array_equal(worker.shown()[1], np.ones(3))
    worker.stop()
