"""The benchmark scripts run at tiny sizes and write the JSON they promise (no timing is asserted)."""

from __future__ import annotations

import json
import math
import os
import statistics
import subprocess
import sys
from pathlib import Path

import pytest

from codeps_jax.runtime import host_memory

pytestmark = pytest.mark.slow

ROOT = Path(__file__).resolve().parents[1]
BENCH = ROOT / "benchmarks"
TIMEOUT_S = 1800  # a guard against a hung script, far above what a script's compiles need

# The scripts import the codeps_jax of this checkout (a script's own folder, not the working
# directory, heads sys.path, so an installed copy elsewhere would win otherwise).
ENV = dict(os.environ,
           PYTHONPATH=os.pathsep.join(filter(None, [str(ROOT), os.environ.get("PYTHONPATH")])))

ADAPT_KEYS = {"target_size", "source_size", "encoder", "device", "median_s", "min_s", "max_s",
              "compile_s", "peak_rss_gb", "breakdown"}


class _Benchmarks:
    """Benchmark subprocesses, started once for the module and waited for by the tests.

    pretrain.py runs in the background while the tests before its own run the other scripts in
    the foreground; scaling.py's first point loads the compare test's compiled step from the
    persistent compilation cache (conftest.py sets JAX_COMPILATION_CACHE_DIR, which the
    subprocesses inherit).
    """

    def __init__(self, out: Path):
        self.out = out
        self.procs: dict[str, subprocess.Popen] = {}

    def start(self, name: str, *args: str) -> None:
        log = open(self.out / f"{name}.log", "w")
        self.procs[name] = subprocess.Popen(
            [sys.executable, str(BENCH / f"{name}.py"), *args, "--json", str(self.json(name))],
            cwd=ROOT, stdout=log, stderr=subprocess.STDOUT, env=ENV)
        log.close()

    def json(self, name: str) -> Path:
        return self.out / f"{name}.json"

    def wait(self, name: str) -> int:
        return self.procs[name].wait(timeout=TIMEOUT_S)

    def result(self, name: str) -> dict:
        rc = self.wait(name)
        log = (self.out / f"{name}.log").read_text()
        assert rc == 0, f"{name}.py exited with {rc}:\n{log[-4000:]}"
        return json.loads(self.json(name).read_text())

    def stop(self) -> None:
        for proc in self.procs.values():
            if proc.poll() is None:
                proc.kill()
                proc.wait()


@pytest.fixture(scope="module")
def bench(tmp_path_factory):
    b = _Benchmarks(tmp_path_factory.mktemp("benchmarks"))
    b.start("pretrain", "--encoder", "18", "--size", "32,64", "--batch", "2", "--iters", "2",
            "--devices", "1,2")
    yield b
    b.stop()


def _positive_finite(value) -> bool:
    return isinstance(value, (int, float)) and math.isfinite(value) and value > 0


def _assert_adapt_step_keys(r):
    """adapt_step.py's JSON at the TINY sizes has the promised keys, positive and ordered."""
    assert ADAPT_KEYS <= set(r), ADAPT_KEYS - set(r)
    assert r["target_size"] == [32, 64] and r["source_size"] == [32, 64] and r["encoder"] == 18
    assert isinstance(r["device"], str) and r["device"]
    for key in ("median_s", "min_s", "max_s", "compile_s", "peak_rss_gb"):
        assert _positive_finite(r[key]), (key, r[key])
    assert r["min_s"] <= r["median_s"] <= r["max_s"]
    assert r["iters"] >= 5
    assert _positive_finite(r["breakdown"]["host"])


def _run_script(name, *args, out):
    proc = subprocess.run([sys.executable, str(BENCH / name), *args, "--json", str(out)],
                          cwd=ROOT, env=ENV, capture_output=True, text=True, timeout=TIMEOUT_S)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-4000:]
    return json.loads(out.read_text())


# the sizes of the scaling test's first point: it loads this step from the persistent cache
TINY = ("--encoder", "18", "--target-size", "32,64", "--source-size", "32,64")


def test_compare_torch_alternates_the_programs_and_reports_ratios(tmp_path):
    """adapt_step.py and torch_reference.py's two workloads, alternately, twice each; each run's
    own JSON is kept in `runs`: adapt_step.py's keys and the torch reference's passes and keys
    are checked on those."""
    r = _run_script("adapt_step.py", "--compare-torch", *TINY, "--iters", "2", "--repeats", "2",
                    "--torch-malloc", "default", out=tmp_path / "compare.json")
    names = ["ours", "torch_release", "torch_lean"]
    assert list(r["summary"]) == names and r["repeats"] == 2
    for name in names:
        runs = r["runs"][name]
        assert len(runs) == 2
        medians = [run["median_s"] for run in runs]
        assert r["summary"][name]["medians_s"] == medians
        assert r["summary"][name]["median_s"] == pytest.approx(statistics.median(medians))
        assert r["summary"][name]["peak_rss_gb"] == max(run["peak_rss_gb"] for run in runs)
        assert all(_positive_finite(run["peak_rss_gb"]) for run in runs)
    assert [run["program"] for run in r["runs"]["ours"]] == ["ours", "ours"]
    for run in r["runs"]["ours"]:
        _assert_adapt_step_keys(run)
    # our program re-executes itself with huge-page malloc, as the command line does; torch's
    # release workload runs with glibc's default, as the release does
    if host_memory.huge_pages_available():
        assert all(f"{host_memory.TUNABLE}=1" in run["glibc_tunables"] for run in r["runs"]["ours"])
    assert all(host_memory.TUNABLE not in run["glibc_tunables"] for run in r["runs"]["torch_release"])
    for workload in ("release", "lean"):
        for t in r["runs"][f"torch_{workload}"]:
            assert t["workload"] == workload and t["threads"] == 2
            assert (t["target_size"], t["source_size"], t["encoder"]) == ([32, 64], [32, 64], 18)
            # release: 3 evaluations (1 + 2 + 2 images) + 4 triplets x 3 frames (1 + 2 + 2 + 3
            # images) + the mixed pair; lean: one pass at each size over the 7 images the losses use
            assert (t["encoder_passes"], t["encoder_images"]) == ((2, 7) if workload == "lean" else (16, 31))
            assert t["iters"] == 2 and len(t["times_s"]) == 2 and t["loss_finite"] is True
            for key in ("median_s", "min_s", "max_s", "peak_rss_gb"):
                assert _positive_finite(t[key]), (key, t[key])
            assert t["min_s"] <= t["median_s"] <= t["max_s"]
    for torch_name in names[1:]:
        ratio = r["ratios"][f"{torch_name}/ours"]
        t, o = r["summary"][torch_name], r["summary"]["ours"]
        assert ratio["speed"] == pytest.approx(t["median_s"] / o["median_s"])
        assert ratio["rss"] == pytest.approx(o["peak_rss_gb"] / t["peak_rss_gb"])


def test_scaling_runs_every_sweep_and_plots_it(bench):
    plots = bench.out / "plots"
    # The image sweep's 32x64 point is the compare test's program (run before this one, in the
    # persistent cache); 64x64 and the replay sweep's 0:0 are the only new compiles (the replay
    # sweep's 2:2 point is the image sweep's first).
    bench.start("scaling", "--encoder", "18", "--image-sizes", "32,64;64,64",
                "--replay-counts", "2:2,0:0", "--capacities", "50,100", "--offers", "3",
                "--dataset-sizes", "100,200", "--source-capacity", "10", "--iters", "2",
                "--plots", str(plots))
    r = bench.result("scaling")
    assert r["sweeps_run"] == ["image", "replay", "buffer", "source"]
    assert set(r["sweeps"]) == {"image", "replay", "buffer", "source"}
    x_values = {"image": [2048, 4096], "replay": [7, 1], "buffer": [50, 100], "source": [100, 200]}
    for name, sweep in r["sweeps"].items():
        assert [p[sweep["x"]] for p in sweep["points"]] == x_values[name], name
        for p in sweep["points"]:
            assert _positive_finite(p["median_s"]) and p["min_s"] <= p["median_s"], (name, p)
        assert math.isfinite(sweep["loglog_slope"]), name
        png = Path(sweep["plot"])
        assert png.name == f"scaling_{name}.png" and png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    for p in r["sweeps"]["image"]["points"] + r["sweeps"]["replay"]["points"]:
        assert _positive_finite(p["compile_s"])
    assert math.isfinite(r["sweeps"]["replay"]["seconds_per_image"])
    assert [p["kept"] <= p["offers"] for p in r["sweeps"]["buffer"]["points"]] == [True, True]
    assert _positive_finite(r["peak_rss_gb"])


def test_pretrain_measures_one_and_two_devices(bench):
    r = bench.result("pretrain")
    assert (r["encoder"], r["size"], r["batch"]) == (18, [32, 64], 2)
    runs = r["runs"]
    assert [run["devices"] for run in runs] == [1, 2]
    assert [run["per_device_batch"] for run in runs] == [2, 1]
    for run in runs:
        for key in ("median_s", "min_s", "max_s", "compile_s", "images_per_s", "speedup",
                    "peak_rss_gb"):
            assert _positive_finite(run[key]), (key, run[key])
        assert run["loss_finite"] is True
        assert run["images_per_s"] == pytest.approx(2 / run["median_s"])
    assert runs[0]["speedup"] == pytest.approx(1.0)


def test_photometric_floor_ranks_the_truth_first_and_scores_a_checkpoint(tmp_path):
    import jax
    from codeps_jax.files.checkpoint import architecture_of, save_model
    from codeps_jax.models.codeps import CoDEPSNet

    net = CoDEPSNet(encoder_depth=18, pose_encoder_depth=18)
    model = save_model(tmp_path / "model", net.init(jax.random.PRNGKey(0), (32, 64)),
                       architecture_of(net))
    out = tmp_path / "floor.json"
    proc = subprocess.run(
        [sys.executable, str(BENCH / "photometric_floor.py"), "--size", "32,96", "--frames", "10",
         "--max-triplets", "3", "--checkpoint", str(model), "--json", str(out)],
        cwd=ROOT, env=ENV, capture_output=True, text=True, timeout=TIMEOUT_S)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-4000:]
    r = json.loads(out.read_text())
    assert r["size"] == [32, 96] and 1 <= r["triplets"] <= 3
    truth = r["truth"]
    for name, value in truth.items():
        assert math.isfinite(value) and value > 0, (name, value)
        if name != "true_depth_true_pose":
            assert truth["true_depth_true_pose"] < value, (name, truth)
    row = r["checkpoints"][str(model)]
    assert set(row) == {"abs_rel", "depth_to_true", "translation_to_true", "pred_depth_pred_pose",
                        "pred_depth_scaled_true_pose", "true_depth_pred_pose"}
    assert all(_positive_finite(v) for v in row.values()), row


def test_conv_grads_times_both_lowerings_and_checks_their_gradients(bench):
    bench.start("conv_grads", "--shapes", "1,8,12,64,14;1,40,30,6,8,7,2", "--repeats", "2")
    r = bench.result("conv_grads")
    assert [row["shape"] for row in r["rows"]] == [[1, 8, 12, 64, 14, 3, 1],
                                                   [1, 40, 30, 6, 8, 7, 2]]
    for row in r["rows"]:
        for key in ("forward_ms", "xla_fwd_bwd_ms", "auto_fwd_bwd_ms", "speedup"):
            assert _positive_finite(row[key]), (key, row)
        assert row["max_rel_grad_diff"] < 1e-4, row


def test_step_parts_times_both_settings_of_a_conv_threshold(tmp_path):
    out = tmp_path / "step_parts.json"
    proc = subprocess.run(
        [sys.executable, str(BENCH / "step_parts.py"), "--encoder", "18", "--target-size", "32,96",
         "--source-size", "64,64", "--set", "_GRAD_MIN_CIN=1000000000", "--rounds", "2",
         "--json", str(out)], cwd=ROOT, env=ENV, capture_output=True, text=True, timeout=TIMEOUT_S)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    r = json.loads(out.read_text())
    assert r["variant"] == {"_GRAD_MIN_CIN": 1000000000} and r["default"] == {"_GRAD_MIN_CIN": 64}
    for part in ("heads", "pose_network"):
        row = r["parts"][part]
        assert len(row["default_times_s"]) == len(row["variant_times_s"]) == 2
        assert all(_positive_finite(t) for t in row["default_times_s"] + row["variant_times_s"])
        assert row["speedup"] == pytest.approx(statistics.median(
            a / b for a, b in zip(row["default_times_s"], row["variant_times_s"])))
    # with the matmul gradients off, the semantic head's 240->14 convolution (64x64 maps) takes
    # XLA's gradients: fewer dots in the variant's program of the heads
    assert r["parts"]["heads"]["dots_variant"] < r["parts"]["heads"]["dots_default"]
    # a name the lowering does not have is refused, naming the ones it has
    bad = subprocess.run([sys.executable, str(BENCH / "step_parts.py"), "--set", "_NO_SUCH=1"],
                         cwd=ROOT, env=ENV, capture_output=True, text=True, timeout=120)
    assert bad.returncode == 2 and "_GRAD_MIN_CIN" in bad.stderr
