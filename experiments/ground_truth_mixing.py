"""Ground-truth mixing: a diagnostic, not an online method.

The online loop of CoDEPS with one change: the two mixed images paste the target's own labels
instead of the EMA model's pseudo-labels (the target buffer keeps each frame's labels for that).
On a labelled stream this bounds what the cross-domain mixing can give; the gap to CoDEPS is the
cost of the pseudo-labels' errors (docs/notes/synthetic_study.md). Everything else is the package's:
the loop takes this module's `GroundTruthMixing` as its `batching` (`batches.Batching`): its
batches carry `mix_target_labels`, and its `mix_labels` rule hands those to the adaptation step's
mixes in place of the EMA model's pseudo-labels.

Run from the repository root (the target must have semantic labels):

  python experiments/ground_truth_mixing.py --config experiments/configs/ground_truth_mixing.yaml \
      --checkpoint runs/pretrain --out runs/ground_truth_mixing [--set KEY=VALUE ...]
"""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path
from typing import Sequence

import jax.numpy as jnp
import numpy as np

from codeps_jax.cli import default_cache, enable_compilation_cache
from codeps_jax.config import Config, load_config
from codeps_jax.data.sample import Sample, resize_sample
from codeps_jax.errors import UserError
from codeps_jax.files.checkpoint import load_model
from codeps_jax.online import batches, run as online
from codeps_jax.online.buffers import TargetBuffer
from codeps_jax.report import tables

METHOD = "ground_truth_mixing"


def _labels(sample: Sample) -> np.ndarray:
    if sample.semantic is None:
        raise UserError(f"ground-truth mixing needs labelled target frames; frame {sample.name!r} "
                        f"has no semantic labels")
    return sample.semantic


class _Drawn:
    """The target buffer as `batches.assemble_batch` uses it, remembering the indices it drew."""

    def __init__(self, buffer: TargetBuffer):
        self.buffer, self.indices = buffer, np.zeros(0, np.int64)

    def sample(self, n: int) -> np.ndarray:
        self.indices = self.buffer.sample(n)
        return self.indices

    def get(self, indices) -> dict:
        return self.buffer.get(indices)


class GroundTruthMixing(batches.MethodBatching):
    """The `batching` of `online.adapt` for this diagnostic: the method's, plus the labels."""

    @staticmethod
    def make_target_buffer(config: Config, hw: tuple[int, int], feature_dim: int) -> TargetBuffer:
        """The method's target buffer, whose items also hold the frame's labels [H, W] uint8."""
        spec = {**batches.target_spec(hw), "semantic": (tuple(hw), np.uint8)}
        return batches.make_target_buffer(config, hw, feature_dim, spec=spec)

    @staticmethod
    def target_item(sample: Sample, hw: tuple[int, int], config: Config) -> dict:
        """The method's item and the frame's labels at the buffer's size `hw` (nearest)."""
        return {**batches.target_item(sample, hw, config),
                "semantic": _labels(resize_sample(sample, hw))}

    @staticmethod
    def batch_spec(config: Config, target_hw: tuple[int, int], source_hw: tuple[int, int]) -> dict:
        """The method's {name: (shape, dtype)} plus `mix_target_labels` (see `assemble_batch`)."""
        rows = min(2, 1 + config.adapt.batch.target_replay)
        return {**batches.batch_spec(config, target_hw, source_hw),
                "mix_target_labels": ((rows, *target_hw), np.uint8)}

    @staticmethod
    def assemble_batch(sample: Sample, target_buffer: TargetBuffer, source_buffer,
                       config: Config) -> dict:
        """The method's batch (the same draws) plus `mix_target_labels` uint8
        [min(2, 1 + Nt), Ht, Wt]: the labels of the two images the mixes cut from, the online
        frame and target-replay slot 0 (the online frame again while the buffer is empty);
        stored labels of another stage's size are fitted to this one by nearest neighbour."""
        drawn = _Drawn(target_buffer)
        batch = batches.assemble_batch(sample, drawn, source_buffer, config)
        online_labels = _labels(sample)
        rows = [online_labels]
        if config.adapt.batch.target_replay:
            replay = online_labels
            if len(drawn.indices):
                item = target_buffer.get(drawn.indices[:1])
                replay = item["semantic"][0]
                if replay.shape != online_labels.shape:
                    fitted = resize_sample(Sample(frames=item["frames"][0], semantic=replay,
                                                  intrinsics=tuple(float(v) for v in
                                                                   item["intrinsics"][0])),
                                           sample.hw)
                    replay = fitted.semantic
            rows.append(replay)
        batch["mix_target_labels"] = np.stack(rows).astype(np.uint8)
        return batch

    @staticmethod
    def mix_labels(ema_logits, batch, mixing):
        """The labels the batch carries, in place of the EMA model's pseudo-labels (traced)."""
        return batch["mix_target_labels"].astype(jnp.int32)


def run(config: Config, checkpoint: Path, out: Path, **adapt_kwargs) -> dict:
    """The online run of `config` from the model at `checkpoint` with ground-truth mixing;
    `adapt_kwargs` go to `online.adapt` (resume, max_frames, ...). Returns its metrics."""
    net, variables = load_model(Path(checkpoint))
    m = config.model
    if (m.encoder_depth, m.pose_encoder_depth, m.num_classes) != (
            net.encoder_depth, net.pose_encoder_depth, net.num_classes):
        raise UserError(f"checkpoint {str(checkpoint)!r} does not fit the config's model {m}")
    adapt_kwargs.setdefault("method", METHOD)
    return online.adapt(config, net, variables, Path(out), batching=GroundTruthMixing(),
                        **adapt_kwargs)


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--config", required=True, help="YAML config with a labelled target")
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                        help="dotted override (repeatable)")
    parser.add_argument("--checkpoint", required=True, help="the model to adapt")
    parser.add_argument("--out", required=True, help="output directory")
    parser.add_argument("--max-frames", type=int, default=None)
    parser.add_argument("--resume", action="store_true")
    parser.add_argument("--method", default=METHOD, help=f"name in the results (default {METHOD})")
    args = parser.parse_args(argv)
    enable_compilation_cache(default_cache())
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(message)s", stream=sys.stderr)
    try:
        metrics = run(load_config(args.config, args.overrides), Path(args.checkpoint),
                      Path(args.out), resume=args.resume, max_frames=args.max_frames,
                      method=args.method)
    except UserError as e:
        print(f"ground_truth_mixing: error: {e}", file=sys.stderr)
        return 2
    print(tables.format_table({metrics["method"]: metrics}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
