"""Asynchronous adaptation: frames arrive on a clock, a worker thread updates beside the predictions.

The online loop's main thread takes each frame when it arrives, predicts it with the newest
published parameters and offers it to an `UpdateWorker`; the worker runs one update at a time on
the newest frame it can take and publishes the new train state as one reference (an immutable
pytree), so a reader never sees parameters of two different updates. The step may donate its
state (its buffers become the next state's): the predictions then read what `show` made of each
state (a copy of the weights they need), and a reader of the whole state pauses the worker
between two updates (`pause`, `paused`, `resume`) so that no update takes it meanwhile. Frames
the worker cannot take are still predicted (and offered to the target buffer by the loop); the
main thread never waits for an update.

Time comes from an injectable clock (`RealClock`; tests use `ManualClock`), so the scheduling is
tested without sleeping.
"""

from __future__ import annotations

import collections
import threading
import time
from typing import Any, Callable, Protocol


class Clock(Protocol):
    def now(self) -> float: ...

    def sleep_until(self, t: float) -> None: ...


class RealClock:
    """Wall-clock seconds (`time.perf_counter`)."""

    def now(self) -> float:
        return time.perf_counter()

    def sleep_until(self, t: float) -> None:
        delay = t - time.perf_counter()
        if delay > 0:
            time.sleep(delay)


class ManualClock:
    """A clock that moves only when told: `sleep_until` jumps to the time asked for, `advance`
    adds seconds (e.g. a fake step's cost). Thread-safe."""

    def __init__(self, start: float = 0.0):
        self._t = float(start)
        self._lock = threading.Lock()

    def now(self) -> float:
        with self._lock:
            return self._t

    def sleep_until(self, t: float) -> None:
        with self._lock:
            self._t = max(self._t, float(t))

    def advance(self, seconds: float) -> None:
        with self._lock:
            self._t += float(seconds)


class Arrivals:
    """Arrival times of a stream at `fps` frames per second from the first `wait` on (None: each
    frame is there as soon as it is asked for, as for a folder read as fast as it is predicted).

    `wait(n)` blocks until frame n (counted from the first call) has arrived and returns how late
    the caller is, in seconds (0 when it had to wait).
    """

    def __init__(self, fps: float | None, clock: Clock):
        if fps is not None and not fps > 0:
            raise ValueError(f"fps must be positive, got {fps}")
        self.fps, self.clock = fps, clock
        self._start: float | None = None

    def wait(self, n: int) -> float:
        if self._start is None:
            self._start = self.clock.now()
        if self.fps is None:
            return 0.0
        due = self._start + n / self.fps
        late = self.clock.now() - due
        if late < 0:
            self.clock.sleep_until(due)
            return 0.0
        return late


class UpdateWorker:
    """A thread that applies `update(state, item) -> (state, info)` to offered items, one at a
    time, and publishes each new state.

    The queue holds at most `queue_size` items; offering to a full queue drops its oldest item
    (counted in `displaced`), so the worker always takes the newest frames and the offering thread
    never blocks. An exception in `update` stops the worker and is raised again by the next
    `offer`, `published` or `stop` call. With `ready`, the worker takes no item before that
    event is set (e.g. its update step compiling in the background): items offered meanwhile
    displace each other as usual, so its first update is on the newest one, and `stop` does not
    wait for it. `show(state)`, called on the initial state and in the worker after each update,
    gives what `shown` returns (by default the state itself).

    Attributes:
      updates: updates done; infos: the `info` of each, in order; displaced: items dropped unseen.
    """

    def __init__(self, update: Callable[[Any, Any], tuple[Any, Any]], state: Any, *,
                 queue_size: int = 1, name: str = "update-worker",
                 ready: threading.Event | None = None, show: Callable[[Any], Any] | None = None):
        if queue_size < 1:
            raise ValueError(f"queue_size must be >= 1, got {queue_size}")
        self._update = update
        self._state = state
        self._shown = state if show is None else show(state)
        self._show = show
        self._held = False
        self._queue: collections.deque = collections.deque()
        self._queue_size = queue_size
        self._cond = threading.Condition()
        self._stopping = False
        self._error: BaseException | None = None
        self.updates = 0
        self.displaced = 0
        self.infos: list = []
        self._ready = ready
        self._thread = threading.Thread(target=self._loop, name=name, daemon=True)

    def start(self) -> "UpdateWorker":
        self._thread.start()
        return self

    def offer(self, item: Any) -> bool:
        """Queues `item`; False when that pushed an older item out unseen."""
        with self._cond:
            self._raise_error()
            pushed_out = len(self._queue) >= self._queue_size
            if pushed_out:
                self._queue.popleft()
                self.displaced += 1
            self._queue.append(item)
            self._cond.notify()
            return not pushed_out

    def published(self) -> tuple[int, Any]:
        """(number of updates, the state after them): one consistent pair."""
        with self._cond:
            self._raise_error()
            return self.updates, self._state

    def shown(self) -> tuple[int, Any]:
        """(number of updates, what `show` made of the state after them): one consistent pair."""
        with self._cond:
            self._raise_error()
            return self.updates, self._shown

    def pause(self) -> None:
        """Asks the worker to start no new update (the running one finishes); does not wait."""
        with self._cond:
            self._raise_error()
            self._held = True

    def paused(self) -> bool:
        """Paused and no update running: the published state stays as it is until `resume`,
        and may be read whole (e.g. saved) although the next update would donate it."""
        with self._cond:
            self._raise_error()
            return self._held and not self._busy

    def resume(self) -> None:
        with self._cond:
            self._held = False
            self._cond.notify_all()

    def publish(self, state: Any) -> None:
        """Replaces the published state: the next update starts from it (e.g. the full train
        state, built once the update step has compiled, in place of the weights that the
        predictions used meanwhile)."""
        with self._cond:
            self._raise_error()
            self._state = state

    def idle(self) -> bool:
        """Nothing queued and no update running."""
        with self._cond:
            return not self._queue and not self._busy

    def stop(self, timeout: float | None = None) -> None:
        """Lets the running update finish (its state is published), drops what is queued and
        joins the thread."""
        with self._cond:
            self._stopping = True
            self._cond.notify_all()
        if self._thread.is_alive():
            self._thread.join(timeout)
        with self._cond:
            self._raise_error()

    _busy = False

    def _raise_error(self) -> None:
        if self._error is not None:
            raise RuntimeError("the update worker failed") from self._error

    def _loop(self) -> None:
        while self._ready is not None and not self._ready.wait(0.05):
            with self._cond:
                if self._stopping:
                    self._queue.clear()
                    return
        while True:
            with self._cond:
                while (not self._queue or self._held) and not self._stopping:
                    self._cond.wait()
                if self._stopping:
                    self._queue.clear()
                    return
                item = self._queue.popleft()
                state = self._state
                self._busy = True
            try:
                state, info = self._update(state, item)
                shown = state if self._show is None else self._show(state)
            except Exception as e:  # handed to the main thread, which raises it
                with self._cond:
                    self._error, self._busy, self._stopping = e, False, True
                    self._cond.notify_all()
                return
            with self._cond:
                self._state, self._shown = state, shown
                self.updates += 1
                self.infos.append(info)
                self._busy = False
                self._cond.notify_all()
