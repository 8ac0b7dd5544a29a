"""The study runner: the interval against scipy and a closed form, the pairing stream by stream,
arms from names and specs, and a killed study that continues and reuses its finished runs."""

import json
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy import stats

from codeps_jax.config import load_config
from codeps_jax.errors import ConfigError
from codeps_jax.jobs import study


@given(st.lists(st.floats(-100, 100, allow_nan=False), min_size=2, max_size=12),
       st.sampled_from([0.9, 0.95, 0.99]))
@settings(max_examples=60, deadline=None)
def test_t_interval_is_scipys_one_sample_t_interval(values, confidence):
    mean, low, high = study.t_interval(values, confidence)
    ci = stats.ttest_1samp(values, 0.0).confidence_interval(confidence)
    assert mean == pytest.approx(np.mean(values), abs=1e-9)
    if np.std(values) == 0:
        assert low == pytest.approx(mean) and high == pytest.approx(mean)
    else:
        assert low == pytest.approx(ci.low, rel=1e-9, abs=1e-9)
        assert high == pytest.approx(ci.high, rel=1e-9, abs=1e-9)


def test_t_interval_known_answer():
    # n = 5, mean 2, sd sqrt(2.5); t_{0.975, 4} = 2.7764451...
    mean, low, high = study.t_interval([0.0, 1.0, 2.0, 3.0, 4.0])
    half = 2.7764451051977987 * math.sqrt(2.5) / math.sqrt(5)
    assert (mean, low, high) == pytest.approx((2.0, 2.0 - half, 2.0 + half), rel=1e-12)
    assert study.t_interval([3.0]) == (3.0, None, None)
    with pytest.raises(ValueError, match="finite"):
        study.t_interval([1.0, float("nan")])


def _record(arm, stream, miou, pretrain_seed=0, abs_rel=None):
    p = {"miou": miou}
    if abs_rel is not None:
        p["abs_rel"] = abs_rel
    return {"arm": arm, "stream": stream, "pretrain_seed": pretrain_seed,
            "metrics": {"protocol_1": p}}


def test_differences_are_paired_by_stream_not_by_position():
    # the baseline's streams differ a lot; the arm is the baseline + a known shift per stream
    base = {"0": 10.0, "1": 50.0, "2": 30.0, "3": 70.0, "4": 20.0}
    shift = {"0": 1.0, "1": 2.0, "2": 1.5, "3": 0.5, "4": 1.0}
    records = [_record("codeps", s, base[s] + shift[s]) for s in reversed(base)]  # reversed order
    records += [_record(study.BASELINE, s, v) for s, v in base.items()]
    records.append(_record("codeps", "9", 99.0))  # no baseline on stream 9: not paired
    units, diffs = study.paired_differences(records, "codeps", "protocol_1", "miou")
    assert units == [(0, s) for s in sorted(base)]
    assert diffs == pytest.approx([shift[s] for s in sorted(base)])
    d = study.analyze(records, ["codeps"])["codeps"]["protocol_1.miou"]["difference"]
    assert d["mean"] == pytest.approx(np.mean(list(shift.values())))
    assert d["excludes_zero"] and d["verdict"] == "better"
    # unpaired, the spread of the streams would swamp the shift: the interval would hold 0
    unpaired = stats.ttest_ind([base[s] + shift[s] for s in base], list(base.values()))
    assert unpaired.pvalue > 0.5


def test_verdict_follows_the_metrics_direction_and_says_cannot_tell():
    records = [_record(study.BASELINE, s, 40.0, abs_rel=0.5) for s in "01234"]
    records += [_record("a", s, 40.0 + d, abs_rel=0.5 - 0.1) for s, d in zip("01234", [1, -1, 2, -2, 0.5])]
    res = study.analyze(records, ["a"])["a"]
    assert res["protocol_1.miou"]["difference"]["verdict"] == "cannot tell"
    # the same shift on every stream: a zero-width interval away from 0
    assert res["protocol_1.abs_rel"]["difference"]["verdict"] == "better"
    records = [_record(study.BASELINE, s, 40.0, abs_rel=0.5) for s in "01234"]
    records += [_record("a", s, 40.0, abs_rel=0.4 + 0.01 * i) for i, s in enumerate("01234")]
    d = study.analyze(records, ["a"])["a"]["protocol_1.abs_rel"]["difference"]
    assert d["verdict"] == "better" and d["high"] < 0


def test_several_pretrainings_report_their_own_means():
    records = []
    for p, shift in ((0, 1.0), (1, 3.0)):
        for s, noise in zip("012", (0.0, 0.1, -0.1)):
            records.append(_record(study.BASELINE, s, 40.0, pretrain_seed=p))
            records.append(_record("a", s, 40.0 + shift + noise, pretrain_seed=p))
    d = study.analyze(records, ["a"])["a"]["protocol_1.miou"]["difference"]
    assert d["n"] == 6 and d["per_pretraining_mean"] == pytest.approx({"0": 1.0, "1": 3.0})


def test_arms_by_name_and_by_spec():
    assert study.shipped_arm("codeps") == study.Arm("codeps")
    online = study.shipped_arm("online_only")
    assert sorted(online.overrides) == ["adapt.batch.mixed=0", "adapt.batch.source_replay=0",
                                        "adapt.batch.target_replay=0"]
    # every shipped ablation's overrides rebuild the ablation config on its own base
    from codeps_jax.jobs.demo import packaged_config
    for path in sorted(packaged_config("ablations").glob("*.yaml")):
        arm = study.shipped_arm(path.stem)
        via_overrides = load_config(packaged_config("cityscapes_to_kitti360.yaml"), arm.overrides)
        assert via_overrides.adapt == load_config(path).adapt, path.stem
        assert via_overrides.replay_buffer == load_config(path).replay_buffer, path.stem
    arm = study.parse_arm("no_hm=--set adapt.histogram_matching=false adapt.mixing.histogram_matching=false")
    assert arm == study.Arm("no_hm", ("adapt.histogram_matching=false",
                                      "adapt.mixing.histogram_matching=false"))
    with pytest.raises(ConfigError, match="unknown arm 'nope'"):
        study.parse_arm("nope")
    with pytest.raises(ConfigError, match="KEY=VALUE"):
        study.parse_arm("x=adapt.lr")
    with pytest.raises(ConfigError, match="baseline"):
        study.parse_arm("only_source=adapt.lr=1")


def test_parse_seeds():
    assert study.parse_seeds("5") == ["0", "1", "2", "3", "4"]
    assert study.parse_seeds("3,7,11") == ["3", "7", "11"]
    assert study.parse_seeds("00,02") == ["00", "02"]
    assert study.parse_seeds("7,") == ["7"]
    for bad in ("0", "1,1", ","):
        with pytest.raises(ConfigError, match="--seeds"):
            study.parse_seeds(bad)


def test_flatten_overrides_round_trips_through_the_config():
    data = {"adapt": {"batch": {"mixed": 0}, "ema": {"modules": ["semantic_head", "depth_head"]},
                      "lr": 0.0002}, "replay_buffer": {"source_sampling": "random"}}
    config = load_config(None, study.flatten_overrides(data))
    assert config.adapt.batch.mixed == 0 and config.adapt.lr == 0.0002
    assert config.adapt.ema.modules == ("semantic_head", "depth_head")
    assert config.replay_buffer.source_sampling == "random"


class _Killed(Exception):
    pass


def _fake_adapt(calls, kill_after=None):
    """A run function whose metrics are a known function of the run's config: mIoU = 40 + the
    stream's seed + 2 when the arm updates; it raises after `kill_after` calls."""

    def run_fn(cfg, folder, run):
        if kill_after is not None and len(calls) >= kill_after:
            raise _Killed()
        calls.append((run.arm.name, run.stream, cfg.target.seed, cfg.seed))
        folder.mkdir(parents=True, exist_ok=True)
        miou = 40.0 + cfg.target.seed + (2.0 + 0.1 * cfg.target.seed if cfg.adapt.updates else 0.0)
        return {"protocol_1": {"miou": miou, "abs_rel": 0.5}, "protocol_2": None}

    return run_fn


def test_a_killed_study_continues_and_a_repeated_one_reuses_its_runs(tmp_path):
    config = load_config(None)
    arms = [study.Arm("codeps"), study.Arm("slow_lr", ("adapt.lr=0.00005",))]
    streams = ["0", "1", "2"]
    calls: list = []
    with pytest.raises(_Killed):
        study.run_study(config, arms, streams, tmp_path, run_fn=_fake_adapt(calls, kill_after=4))
    assert len(calls) == 4 and not (tmp_path / "study.json").exists()
    more: list = []
    result = study.run_study(config, arms, streams, tmp_path, run_fn=_fake_adapt(more))
    assert len(more) == 9 - 4  # only the missing runs
    assert set(calls).isdisjoint(more)
    assert sorted(calls + more) == sorted(
        (a, s, int(s), 0) for a in ("only_source", "codeps", "slow_lr") for s in streams)
    d = result["results"]["codeps"]["protocol_1.miou"]["difference"]
    assert d["values"] == pytest.approx([2.0, 2.1, 2.2]) and d["units"] == [[0, s] for s in streams]
    again: list = []
    assert study.run_study(config, arms, streams, tmp_path, run_fn=_fake_adapt(again)) == result
    assert again == []
    on_disk = json.loads((tmp_path / "study.json").read_text())
    assert on_disk["results"]["slow_lr"]["protocol_1.miou"]["difference"]["mean"] == pytest.approx(2.1)
    assert "| codeps |" in (tmp_path / "table.md").read_text()
    assert (tmp_path / "study.png").stat().st_size > 0
    # another arm later: only its runs are new; a changed override is a new run
    later: list = []
    study.run_study(config, [*arms, study.Arm("codeps_b", ("adapt.lr=0.0002",))], streams,
                    tmp_path, run_fn=_fake_adapt(later))
    assert [c[0] for c in later] == ["codeps_b"] * 3


def test_the_run_key_follows_the_config_but_not_the_arms_name(tmp_path):
    a = load_config(None, ["target.seed=1"])
    b = load_config(None, ["target.seed=2"])
    assert study.run_key(a) != study.run_key(b)
    import dataclasses
    assert study.run_key(a) == study.run_key(dataclasses.replace(a, method="other", cache_dir="x"))


def test_pretraining_seeds_multiply_the_grid(tmp_path):
    calls: list = []
    result = study.run_study(load_config(None), [study.Arm("codeps")], ["0", "1"], tmp_path,
                             run_fn=_fake_adapt(calls), pretrain_seeds=(0, 3))
    assert sorted(c[3] for c in calls) == [0, 0, 0, 0, 3, 3, 3, 3]
    assert result["results"]["codeps"]["protocol_1.miou"]["difference"]["n"] == 4


def test_rounding_check_measures_shifts_against_the_first_intervals(tmp_path):
    import importlib.util
    from pathlib import Path

    root = Path(__file__).resolve().parent.parent
    spec = importlib.util.spec_from_file_location("rounding_check",
                                                  root / "experiments" / "rounding_check.py")
    rc = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(rc)

    def made(shift):
        records = [_record(study.BASELINE, s, 40.0 + i) for i, s in enumerate("01234")]
        records += [_record("codeps", s, 41.0 + i + shift + 0.1 * (-1) ** i)
                    for i, s in enumerate("01234")]
        return {"results": study.analyze(records, ["codeps"])}

    a, b = made(0.0), made(0.3)
    by = {(r["arm"], r["what"]): r for r in rc.rows(a, b)}
    d = by["codeps", "difference"]
    half = (a["results"]["codeps"]["protocol_1.miou"]["difference"]["high"]
            - a["results"]["codeps"]["protocol_1.miou"]["difference"]["low"]) / 2
    assert d["shift"] == pytest.approx(0.3) and d["shift_over_half"] == pytest.approx(0.3 / half)
    assert by["only_source", "value"]["shift"] == pytest.approx(0.0)


def _experiment(name):
    import importlib.util
    from pathlib import Path

    root = Path(__file__).resolve().parent.parent
    spec = importlib.util.spec_from_file_location(name, root / "experiments" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_claims_verdicts_follow_the_interval_and_the_metrics_direction():
    judge = _experiment("claims_report").judge
    up = {"low": 0.5, "high": 2.0}
    around = {"low": -0.5, "high": 1.0}
    down = {"low": -2.0, "high": -0.4}
    assert judge(up, "miou", "better") == "holds"
    assert judge(down, "miou", "better") == "does not hold"
    assert judge(around, "miou", "better") == "cannot tell"
    # AbsRel: lower is better, so a negative difference is an improvement
    assert judge(down, "abs_rel", "better") == "holds"
    assert judge(up, "abs_rel", "worse") == "holds"
    # forgetting within 1 point
    assert judge({"low": -0.8, "high": 0.2}, "miou", "within 1") == "holds"
    assert judge({"low": -2.1, "high": -1.2}, "miou", "within 1") == "does not hold"
    assert judge({"low": -1.5, "high": -0.5}, "miou", "within 1") == "cannot tell"
    assert judge(around, "rmse", "near").startswith("holds")
    assert judge(up, "rmse", "near") == "does not hold"


def test_claims_table_reads_the_studies(tmp_path):
    report = _experiment("claims_report")
    records = [{"arm": a, "stream": s, "pretrain_seed": 0,
                "metrics": {"protocol_1": {"miou": 40.0 + i + (2.0 + 0.1 * i if a == "codeps" else 0)}}}
               for a in ("only_source", "codeps") for i, s in enumerate("01234")]
    (tmp_path / "light").mkdir()
    (tmp_path / "light" / "study.json").write_text(json.dumps({"runs": records}))
    text = report.table(tmp_path)
    row = next(line for line in text.splitlines()
               if "Table I" in line and "| light |" in line and "P1 mIoU" in line)
    assert "+2.20" in row and row.endswith("| 5 | holds |")
    assert "| kitti | codeps − only_source | P1 mIoU | not run |" in text


def test_claims_pretraining_table_gives_the_interval_over_the_pretrainings(tmp_path):
    report = _experiment("claims_report")

    def records(seed, shift):
        return [{"arm": a, "stream": s, "pretrain_seed": seed, "key": f"{a}{s}{seed}",
                 "metrics": {"protocol_1": {"miou": 40.0 + i + (shift + 0.1 * i if a == "codeps" else 0)}}}
                for a in ("only_source", "codeps") for i, s in enumerate("012")]

    for folder, runs in (("light_pretrain", records(0, 1.0) + records(1, 2.0)),
                         ("light_llvm1", records(0, 3.0))):
        (tmp_path / folder).mkdir()
        (tmp_path / folder / "study.json").write_text(json.dumps({"runs": runs}))
    row = next(line for line in report.pretraining_table(tmp_path).splitlines()
               if line.startswith("| P1 mIoU"))
    # per pretraining: shift + mean(0, 0.1, 0.2) = 1.1, 2.1, 3.1; over the three means: t, df 2
    mean, low, high = study.t_interval([1.1, 2.1, 3.1])
    assert "+1.10, +2.10, +3.10" in row and "| 9 |" in row and row.endswith("| 3 |")
    assert f"[{low:+.2f}, {high:+.2f}]" in row
