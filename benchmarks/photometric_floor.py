"""How far trained depth and pose networks are from the photometric loss of the true geometry.

Not a timing. On a synthetic sequence (whose renderer knows the depth and the camera poses) it
prints the photometric loss (the adaptation's depth signal) of

  - the true depth with the true poses (the floor the networks could reach), of the true depth
    scaled by 1.5 and 1/1.5, of a 10 m plane, and of no motion (what the loss must rank worse);
  - each checkpoint's predicted depth with its predicted poses, its depth (median-scaled to the
    truth) with the true poses, and the truth with its predicted poses;

and each checkpoint's depth AbsRel (per-image median scaling) and the ratio of its predicted
translations to the true ones, next to the ratio of its depth to the true depth: a pose network
that has not learned the motion predicts translations far smaller than its depth scale implies.

    python benchmarks/photometric_floor.py --domain midway --size 64,192 \
        --checkpoint runs/pre --checkpoint runs/codeps/adapted --json floor.json
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from codeps_jax.config import PhotometricConfig
from codeps_jax.data import synthetic
from codeps_jax.errors import UserError
from codeps_jax.evaluation import metrics
from codeps_jax.files.checkpoint import load_model
from codeps_jax.method import losses, prediction


def abs_rel(pred: np.ndarray, gt: np.ndarray) -> float:
    """Mean over images of `metrics.depth_errors` AbsRel (median scaling, 0.1-80 m); pred [N,H,W,1]."""
    return float(np.mean([metrics.depth_errors(p[..., 0], g)["abs_rel"] for p, g in zip(pred, gt)]))


def _domain(text: str) -> str:
    try:
        synthetic.domain_style(text)
    except UserError as e:
        raise argparse.ArgumentTypeError(str(e)) from None
    return text


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--domain", default="source", type=_domain,
                    help="a synthetic domain or domain expression (source~target:0.25, ...)")
    ap.add_argument("--size", default="64,128", help="H,W of the rendered frames")
    ap.add_argument("--frames", type=int, default=60, help="length of the rendered sequence")
    ap.add_argument("--max-triplets", type=int, default=24)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--supersample", type=int, default=1,
                    help="render with s x s rays per pixel (odd; 1: no anti-aliasing)")
    ap.add_argument("--checkpoint", action="append", default=[], help="a model directory (repeat)")
    ap.add_argument("--json", required=True)
    args = ap.parse_args(argv)
    h, w = (int(v) for v in args.size.split(","))

    seq = synthetic.render_sequence(args.domain, args.frames, (h, w), seed=args.seed,
                                    supersample=args.supersample)
    poses = seq["poses"]
    ts = [t for t in range(1, args.frames - 1)
          if np.linalg.norm(poses[t, :3, 3] - poses[t - 1, :3, 3]) > 0.2][:args.max_triplets]
    if not ts:
        raise SystemExit("photometric_floor: the camera does not move in this sequence")
    frames = np.stack([seq["rgb"][[t - 1, t, t + 1]] for t in ts]).astype(np.float32) / 255
    gt_depth, gt_T = synthetic.true_geometry(seq, ts)
    k = np.tile(seq["intrinsics"], (len(ts), 1)).astype(np.float32)
    photometric = PhotometricConfig()

    @jax.jit
    def loss(depth, T):
        pe, _ = losses.photometric_and_smoothness(jnp.asarray(frames), depth, 1.0 / depth,
                                                 jnp.asarray(k), T, jax.random.PRNGKey(0),
                                                 photometric)
        return jnp.mean(pe)

    def pe(depth, T) -> float:
        return float(loss(jnp.asarray(depth, jnp.float32), jnp.asarray(T, jnp.float32)))

    still = np.broadcast_to(np.eye(4, dtype=np.float32), gt_T.shape)
    result = {"domain": args.domain, "size": [h, w], "supersample": args.supersample,
              "triplets": len(ts), "truth": {
        "true_depth_true_pose": pe(gt_depth, gt_T),
        "depth_x1.5_true_pose": pe(gt_depth * 1.5, gt_T),
        "depth_/1.5_true_pose": pe(gt_depth / 1.5, gt_T),
        "plane_10m_true_pose": pe(np.full_like(gt_depth, 10.0), gt_T),
        "true_depth_no_motion": pe(gt_depth, still)}, "checkpoints": {}}
    print(f"{args.domain} {h}x{w} (supersample {args.supersample}), {len(ts)} triplets: "
          "photometric loss")
    for name, value in result["truth"].items():
        print(f"  {name:28s} {value:.4f}")

    has_depth = seq["depth"][ts] > 0
    true_t = np.linalg.norm(gt_T[:, :, :3, 3], axis=-1).mean()
    for ckpt in args.checkpoint:
        net, var = load_model(Path(ckpt))
        params, stats = var["params"], var["batch_stats"]
        feats, _ = prediction.encode_frames(net, params, stats, jnp.asarray(frames[:, 1]), False)
        _, depth = net.depth(params["depth_head"], feats)
        depth = np.asarray(depth)
        pred_T = np.asarray(prediction.pair_poses(net, params, stats, jnp.asarray(frames), False)[0])
        scale = float(np.median(gt_depth[..., 0][has_depth]) / np.median(depth[..., 0][has_depth]))
        row = {
            "abs_rel": abs_rel(depth, seq["depth"][ts]),
            "depth_to_true": 1.0 / scale,
            "translation_to_true": float(np.linalg.norm(pred_T[:, :, :3, 3], axis=-1).mean() / true_t),
            "pred_depth_pred_pose": pe(depth, pred_T),
            "pred_depth_scaled_true_pose": pe(depth * scale, gt_T),
            "true_depth_pred_pose": pe(gt_depth / scale, pred_T),
        }
        result["checkpoints"][ckpt] = row
        print(f"  {ckpt}: " + ", ".join(f"{k} {v:.4f}" for k, v in row.items()))
    Path(args.json).write_text(json.dumps(result, indent=2))
    return result


if __name__ == "__main__":
    main()
