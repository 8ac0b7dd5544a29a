"""Update schedules: which frames get an update, the novelty signal, the budget they keep, and
their checkpointed state."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from codeps_jax.cli import build_parser
from codeps_jax.config import ScheduleConfig, load_config
from codeps_jax.errors import ConfigError
from codeps_jax.online.buffers import TargetBuffer
from codeps_jax.online.schedule import UpdateSchedule, novelty


def _decisions(schedule, signals):
    return [schedule.decide(i, s) for i, s in enumerate(signals)]


def test_every_frame_and_every_k():
    assert all(_decisions(UpdateSchedule(ScheduleConfig()), [None] * 7))
    s = UpdateSchedule(ScheduleConfig(kind="every", every=3))
    assert _decisions(s, [None] * 8) == [True, False, False, True, False, False, True, False]
    assert (s.frames, s.updates) == (8, 3)


@given(st.floats(0.01, 1.0), st.integers(1, 400))
def test_budget_updates_exactly_ceil_n_f_frames_evenly_spread(f, n):
    s = UpdateSchedule(ScheduleConfig(kind="budget", budget=f))
    picks = np.flatnonzero(_decisions(s, [None] * n))
    assert len(picks) == math.ceil(n * f - 1e-9) and picks[0] == 0
    if len(picks) > 1:
        assert np.diff(picks).max() <= math.ceil(1 / f)


@settings(max_examples=30, deadline=None)
@given(st.sampled_from([0.1, 0.25, 0.5, 0.75]), st.integers(0, 2 ** 31 - 1))
def test_adaptive_keeps_its_budget(f, seed):
    n = 300
    signals = np.random.default_rng(seed).random(n)
    s = UpdateSchedule(ScheduleConfig(kind="adaptive", budget=f, max_credit=3.0))
    updates = sum(_decisions(s, signals))
    # credit is n*f - updates (+ the starting 1 - f), and stays in [0, max_credit + 1)
    assert n * f - 3.0 <= updates <= n * f + 1.0


def test_adaptive_spends_its_updates_on_novel_frames():
    rng = np.random.default_rng(0)
    n, f = 400, 0.25
    novel = rng.random(n) < f           # a quarter of the frames are much more novel
    signals = np.where(novel, 0.5 + 0.1 * rng.random(n), 0.1 * rng.random(n))
    s = UpdateSchedule(ScheduleConfig(kind="adaptive", budget=f))
    picked = np.array(_decisions(s, signals))
    assert abs(picked.mean() - f) < 0.02
    # credit limits which novel frames it can take (70 % of its picks here); `budget` picks
    # them by chance (~25 %)
    assert (picked & novel).sum() / picked.sum() > 0.6
    budget = np.array(_decisions(UpdateSchedule(ScheduleConfig(kind="budget", budget=f)),
                                 [None] * n))
    assert (picked & novel).sum() > 2 * (budget & novel).sum()


def test_adaptive_is_deterministic_and_resumes_exactly():
    signals = np.random.default_rng(3).random(120)
    cfg = ScheduleConfig(kind="adaptive", budget=0.3, window=16)
    straight = _decisions(UpdateSchedule(cfg), signals)
    assert straight == _decisions(UpdateSchedule(cfg), signals)
    first = UpdateSchedule(cfg)
    head = [first.decide(i, v) for i, v in enumerate(signals[:50])]
    second = UpdateSchedule(cfg)
    second.load_state_dict(first.state_dict())
    tail = [second.decide(i + 50, v) for i, v in enumerate(signals[50:])]
    assert head + tail == straight
    assert (second.frames, second.updates) == (120, sum(straight))
    with pytest.raises(Exception, match="schedule"):
        UpdateSchedule(ScheduleConfig(kind="every")).load_state_dict(first.state_dict())
    with pytest.raises(ValueError, match="novelty"):
        UpdateSchedule(cfg).decide(0, None)


def test_novelty_is_what_the_target_buffer_admits_on():
    rng = np.random.default_rng(1)
    dim, threshold = 16, 0.95
    buf = TargetBuffer({"x": ((1,), np.uint8)}, 50, dim, threshold=threshold)
    assert novelty(rng.normal(size=dim), buf.features) == 1.0
    base = rng.normal(size=dim)
    for k in range(40):
        f = base + rng.normal(size=dim) * (0.05 + 0.05 * k % 0.4)
        stored = np.array(buf.features)
        v = novelty(f, stored)
        if len(stored):  # brute force: one minus the largest cosine
            cos = [np.dot(f, g) / np.linalg.norm(f) / np.linalg.norm(g) for g in stored]
            assert v == pytest.approx(1 - max(cos), abs=1e-12)
        admitted = buf.maybe_add({"x": np.zeros(1, np.uint8)}, f)
        assert admitted == (v > 1 - threshold + 1e-12) or abs(v - (1 - threshold)) < 1e-9


def test_config_and_cli_check_the_schedule():
    assert load_config(None).adapt.schedule.kind == "every_frame"
    for bad in ("adapt.schedule.kind=sometimes", "adapt.schedule.every=0",
                "adapt.schedule.budget=0", "adapt.schedule.budget=1.5", "adapt.fps=-1",
                "adapt.queue_size=0"):
        with pytest.raises(ConfigError, match=bad.split("=")[0]):
            load_config(None, [bad])
    with pytest.raises(ConfigError, match="target_sampling"):
        load_config(None, ["adapt.schedule.kind=adaptive", "replay_buffer.target_sampling=random"])
    with pytest.raises(ConfigError, match="asynchronous"):
        load_config(None, ["adapt.schedule.kind=every", "adapt.asynchronous=true"])
    parser = build_parser()
    base = ["adapt", "--config", "c", "--checkpoint", "k", "--out", "o"]
    args = parser.parse_args(base + ["--schedule", "every:4"])
    assert load_config(None, list(args.schedule)).adapt.schedule == ScheduleConfig(kind="every",
                                                                                   every=4)
    args = parser.parse_args(base + ["--schedule", "adaptive:0.25"])
    assert load_config(None, list(args.schedule)).adapt.schedule.budget == 0.25
    for bad in ("every:0", "budget:2", "adaptive", "often"):
        with pytest.raises(SystemExit):
            parser.parse_args(base + ["--schedule", bad])


def test_fps_without_asynchronous_is_a_user_error(tmp_path, capsys):
    from codeps_jax.cli import main
    config = str(Path(__file__).resolve().parents[1] / "configs" / "synthetic_tiny.yaml")
    code = main(["adapt", "--config", config, "--checkpoint",
                 str(tmp_path / "none"), "--out", str(tmp_path / "o"), "--fps", "5"])
    assert code == 2 and "--fps goes with --asynchronous" in capsys.readouterr().err
