"""Update schedules of the online loop: which frames get an adaptation update (host side, numpy).

Every frame is predicted, scored and offered to the target buffer; a schedule only decides whether
an update runs on it as well. The decisions are deterministic functions of the frame index, the
frames seen so far and (for "adaptive") the novelty of each frame, and the schedule's state is
checkpointed with the run, so a resumed run decides as an uninterrupted one.
"""

from __future__ import annotations

import math
from collections import deque
from typing import Any, Mapping

import numpy as np

from codeps_jax.config import ScheduleConfig
from codeps_jax.errors import CheckpointError


def novelty(feature: np.ndarray, stored: np.ndarray) -> float:
    """One minus the largest cosine similarity of `feature` [D] to the unit-norm rows of
    `stored` [N, D] (a TargetBuffer's `features`); 1.0 when nothing is stored.

    The target buffer admits a frame when this exceeds 1 - its threshold; the schedule reuses it
    as the signal of how much a frame differs from what the model keeps replaying.
    """
    if stored.shape[0] == 0:
        return 1.0
    f = np.asarray(feature, np.float64)
    norm = np.linalg.norm(f)
    if not np.isfinite(norm) or norm == 0.0:
        return 1.0
    return float(1.0 - np.max(stored @ (f / norm)))


class UpdateSchedule:
    """Decides frame by frame whether the online frame gets an update (see `ScheduleConfig`).

    Attributes:
      config: the schedule's settings.
      frames, updates: frames decided on and updates granted so far (the whole run).
    """

    def __init__(self, config: ScheduleConfig):
        self.config = config
        self.frames = 0
        self.updates = 0
        # adaptive: the first frame starts with one full credit
        self._credit = 1.0 - config.budget
        self._recent: deque[float] = deque(maxlen=config.window)

    @property
    def needs_signal(self) -> bool:
        """Whether `decide` needs the frame's novelty (computed from its prediction)."""
        return self.config.kind == "adaptive"

    @property
    def is_default(self) -> bool:
        return self.config.kind == "every_frame"

    def decide(self, index: int, signal: float | None = None) -> bool:
        """Whether frame `index` (of its stage) gets an update; `signal` its novelty (adaptive)."""
        kind, n = self.config.kind, self.frames
        if kind == "every_frame":
            update = True
        elif kind == "every":
            update = index % self.config.every == 0
        elif kind == "budget":  # frame n is updated when ceil(n * f) steps up: frames 0, 1/f, ...
            f = self.config.budget
            update = math.ceil((n + 1) * f - 1e-9) > math.ceil(n * f - 1e-9)
        elif kind == "adaptive":
            update = self._adaptive(signal)
        else:
            raise ValueError(f"unknown schedule kind {kind!r}")
        self.frames += 1
        self.updates += int(update)
        return update

    def _adaptive(self, signal: float | None) -> bool:
        if signal is None or not math.isfinite(signal):
            raise ValueError(f"the adaptive schedule needs a finite novelty, got {signal!r}")
        f = self.config.budget
        self._recent.append(float(signal))
        threshold = float(np.quantile(np.asarray(self._recent), 1.0 - f))
        self._credit += f
        update = self._credit >= 1.0 and (signal >= threshold
                                          or self._credit >= self.config.max_credit)
        if update:
            self._credit -= 1.0
        return update

    def state_dict(self) -> dict[str, Any]:
        return {"kind": self.config.kind, "frames": self.frames, "updates": self.updates,
                "credit": self._credit, "recent": list(self._recent)}

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        if state.get("kind") != self.config.kind:
            raise CheckpointError(f"the checkpoint's update schedule is {state.get('kind')!r}, "
                                  f"this run's is {self.config.kind!r}")
        self.frames, self.updates = int(state["frames"]), int(state["updates"])
        self._credit = float(state["credit"])
        self._recent = deque((float(v) for v in state["recent"]), maxlen=self.config.window)
