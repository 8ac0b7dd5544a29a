"""Per-frame cost of the PyTorch release's online adaptation, re-timed in torch eager on this machine.

The networks are the plain-PyTorch copy of the release's architecture in
`tests/torch_release_model.py` (ResNet encoder, depth / semantic / instance heads, ResNet-18 pose
network). The losses, the mixing and the optimizer step are written here with torch ops. Two
workloads (the list of passes and where the release makes them: "What torch_reference.py
computes" in docs/notes/benchmarks_log.md):

  release  what the release computes per frame: 16 encoder passes over 31 images (the encoder
           runs on all three frames of every sample, on the unused augmented copies and again in
           the EMA / student evaluations before the step), the heads' and the pose network's
           forward and backward, Adam, the EMA update.
  --lean   what the method needs, as a careful PyTorch port would compute it: the encoder on the
           7 images whose features are used (online + 2 replay at the target size, 2 source + 2
           mixed at the source size, in two batched passes), the same losses and updates.

Data loading, histogram matching, augmentation, metrics and the replay buffers' bookkeeping are
not timed (the release does them in data-loader workers); the times are the network work only.

  python benchmarks/torch_reference.py --encoder 101 --target-size 96,352 --source-size 128,256 \
      --iters 3 --json benchmarks/results/torch_release_96x352.json
"""

from __future__ import annotations

import argparse
import copy
import json
import os
import platform
import resource
import statistics
import sys
import time
from pathlib import Path

import torch
import torch.nn.functional as F

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))
from torch_release_model import ReleaseModel  # noqa: E402  (the tests' copy of the architecture)

NUM_CLASSES = 14
NUM_SCALES = 5          # photometric loss scales (release: cfg.depth.num_recon_scales)
SSIM_WEIGHT = 0.85
TOP_K = 0.2             # bootstrapped CE: the hardest 20 % of the pixels
WEIGHTS = {"recon": 10.0, "smooth": 0.001, "semantic_source": 1.0, "semantic_mix": 1.0}
EMA_ALPHA = 0.99
TRAINABLE = ("backbone_pose_sflow", "depth_head", "pose_head", "semantic_head")
FROZEN = ("backbone_po_depth", "instance_head")


def parse_hw(text):
    """"H,W" -> (H, W)."""
    h, w = (int(v) for v in text.split(","))
    return h, w


def peak_rss_gb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024 ** 2


# ----------------------------------------------------------------------------------------------
# Losses (NCHW)

def intrinsics_matrix(k, scale):
    """[B, 4] (fx, fy, cx, cy) at full size -> [B, 3, 3] at 1/scale."""
    m = torch.zeros(k.shape[0], 3, 3)
    m[:, 0, 0], m[:, 1, 1] = k[:, 0] / scale, k[:, 1] / scale
    m[:, 0, 2], m[:, 1, 2], m[:, 2, 2] = k[:, 2] / scale, k[:, 3] / scale, 1.0
    return m


def warp(image, depth, pose, kmat):
    """Samples `image` [B, 3, H, W] where the points of `depth` [B, 1, H, W], moved by `pose`
    [B, 4, 4], project (bilinear, border padding, align_corners=True, as the release)."""
    b, _, h, w = depth.shape
    ys, xs = torch.meshgrid(torch.arange(h, dtype=torch.float32),
                            torch.arange(w, dtype=torch.float32), indexing="ij")
    pix = torch.stack([xs, ys, torch.ones_like(xs)]).view(1, 3, h * w)
    cam = torch.linalg.inv(kmat) @ pix * depth.view(b, 1, h * w)
    cam = torch.cat([cam, torch.ones(b, 1, h * w)], 1)
    proj = kmat @ (pose @ cam)[:, :3]
    uv = proj[:, :2] / (proj[:, 2:3] + 1e-7)
    grid = torch.stack([uv[:, 0] / (w - 1) * 2 - 1, uv[:, 1] / (h - 1) * 2 - 1], -1)
    return F.grid_sample(image, grid.view(b, h, w, 2), padding_mode="border", align_corners=True)


def ssim_loss(x, y):
    """Per-pixel (1 - SSIM) / 2 with a 3x3 window on reflection-padded images, [B, 3, H, W]."""
    x, y = F.pad(x, (1, 1, 1, 1), mode="reflect"), F.pad(y, (1, 1, 1, 1), mode="reflect")
    mu_x, mu_y = F.avg_pool2d(x, 3, 1), F.avg_pool2d(y, 3, 1)
    sigma_x = F.avg_pool2d(x * x, 3, 1) - mu_x ** 2
    sigma_y = F.avg_pool2d(y * y, 3, 1) - mu_y ** 2
    sigma_xy = F.avg_pool2d(x * y, 3, 1) - mu_x * mu_y
    c1, c2 = 0.01 ** 2, 0.03 ** 2
    n = (2 * mu_x * mu_y + c1) * (2 * sigma_xy + c2)
    d = (mu_x ** 2 + mu_y ** 2 + c1) * (sigma_x + sigma_y + c2)
    return torch.clamp((1 - n / d) / 2, 0, 1)


def photo_error(pred, target):
    """SSIM/L1 mix, [B, 1, H, W]."""
    l1 = (pred - target).abs().mean(1, True)
    return SSIM_WEIGHT * ssim_loss(pred, target).mean(1, True) + (1 - SSIM_WEIGHT) * l1


def reconstruction_loss(frames, depth, poses, k, gen):
    """Multi-scale photometric loss with auto-masking: frames (t, t-1, t+1) [B, 3, H, W], depth
    [B, 1, H, W] of frame t, poses (t->t-1, t->t+1) [B, 4, 4], k [B, 4]."""
    h, w = depth.shape[-2:]
    total = 0.0
    for s in range(NUM_SCALES):
        size = (h // 2 ** s, w // 2 ** s)
        scaled = [F.interpolate(f, size, mode="bilinear", align_corners=False) for f in frames]
        d = F.interpolate(depth, size, mode="bilinear", align_corners=False)
        kmat = intrinsics_matrix(k, 2 ** s)
        recon = [photo_error(warp(f, d, p, kmat), scaled[0]) for f, p in zip(scaled[1:], poses)]
        ident = torch.cat([photo_error(f, scaled[0]) for f in scaled[1:]], 1)
        ident = ident + torch.randn(ident.shape, generator=gen) * 1e-5
        per_pixel = torch.cat(recon + [ident], 1).min(1).values
        total = total + per_pixel.mean() / 2 ** s
    return total / NUM_SCALES


def smoothness_loss(image, disp):
    """Edge-aware smoothness of the mean-normalised disparity, [B, 3|1, H, W]."""
    disp = disp / (disp.mean((2, 3), True) + 1e-7)
    gx = (disp[..., :, :-1] - disp[..., :, 1:]).abs()
    gy = (disp[..., :-1, :] - disp[..., 1:, :]).abs()
    ix = (image[..., :, :-1] - image[..., :, 1:]).abs().mean(1, True)
    iy = (image[..., :-1, :] - image[..., 1:, :]).abs().mean(1, True)
    return (gx * torch.exp(-ix)).mean() + (gy * torch.exp(-iy)).mean()


def bootstrapped_ce(probs, labels, weights):
    """The release's semantic loss: cross-entropy of the head's output (its softmax), per-pixel
    weights, mean over the hardest TOP_K of the pixels."""
    loss = (F.cross_entropy(probs, labels, reduction="none") * weights).reshape(-1)
    return torch.topk(loss, int(TOP_K * loss.numel())).values.mean()


def depth_losses(model, frames, feats_t, k, gen):
    """Depth head on frame t, pose network on (t-1, t) and (t, t+1), photometric + smoothness.
    frames: (t, t-1, t+1) [B, 3, H, W]."""
    depth, disp = model.depth_head(feats_t)
    pose_prev = model.pose_head(model.backbone_pose_sflow(torch.cat([frames[1], frames[0]], 1)),
                                invert_pose=True)
    pose_next = model.pose_head(model.backbone_pose_sflow(torch.cat([frames[0], frames[2]], 1)))
    recon = reconstruction_loss(frames, depth, (pose_prev, pose_next), k, gen)
    return recon, smoothness_loss(frames[0], disp), (pose_prev, pose_next)


def cut_mix(source, target, gen, splits=(2, 4), segments=2):
    """Pastes `segments` random cells of a splits[0] x splits[1] grid of the target images
    (resized to the source size) into the source images; also returns the paste mask [B, H, W]."""
    b, _, h, w = source.shape
    target = F.interpolate(target, (h, w), mode="bilinear", align_corners=False)
    mask = torch.zeros(b, h, w, dtype=torch.bool)
    ch, cw = h // splits[0], w // splits[1]
    for i in range(b):
        for cell in torch.randperm(splits[0] * splits[1], generator=gen)[:segments].tolist():
            r, c = divmod(cell, splits[1])
            mask[i, r * ch:(r + 1) * ch, c * cw:(c + 1) * cw] = True
    return torch.where(mask[:, None], target, source), mask


def mixed_labels(target_probs, source_labels, mask):
    """The mixed images' labels: the EMA pseudo-labels (argmax of target_probs [B, C, h, w],
    resized nearest) inside the pasted cells `mask` [B, H, W], the source labels elsewhere."""
    pseudo = F.interpolate(target_probs.argmax(1)[:, None].float(), mask.shape[-2:],
                           mode="nearest")[:, 0].long()
    return torch.where(mask, pseudo, source_labels)


@torch.no_grad()
def ema_update(ema, student):
    """Semantic head: EMA with EMA_ALPHA; the other trained modules: copied (the release's
    update with alpha 0)."""
    for name in TRAINABLE:
        alpha = EMA_ALPHA if name == "semantic_head" else 0.0
        for e, s in zip(getattr(ema, name).parameters(), getattr(student, name).parameters()):
            e.mul_(alpha).add_(s, alpha=1 - alpha)


# ----------------------------------------------------------------------------------------------
# Workloads

def make_models(encoder):
    student = ReleaseModel(encoder_depth=encoder, pose_depth=18, num_classes=NUM_CLASSES)
    for name in FROZEN:
        for p in getattr(student, name).parameters():
            p.requires_grad_(False)
    ema = copy.deepcopy(student)
    for p in ema.parameters():
        p.requires_grad_(False)
    ema.eval()
    optimizer = torch.optim.Adam(student.parameters(), lr=1e-4)  # frozen ones get no grad
    return student, ema, optimizer


def train_mode(model):
    model.train()
    for name in FROZEN:
        getattr(model, name).eval()


def random_frame(gen, target_size, source_size):
    """The tensors of one iteration: triplets (t, t-1, t+1) [B, 3, H, W] in [0, 1]."""
    (ht, wt), (hs, ws) = target_size, source_size

    def triplet(b, h, w):
        return tuple(torch.rand(b, 3, h, w, generator=gen) for _ in range(3))

    def k(b, h, w):
        return torch.tensor([[0.6 * w, 0.6 * w, w / 2, h / 2]] * b)

    return {
        "online": triplet(1, ht, wt), "online_k": k(1, ht, wt),
        "replay": triplet(2, ht, wt), "replay_k": k(2, ht, wt),
        "augmented": triplet(3, ht, wt),
        "source": triplet(2, hs, ws), "source_k": k(2, hs, ws),
        "source_labels": torch.randint(0, NUM_CLASSES, (2, hs, ws), generator=gen),
        "source_weights": torch.ones(2, hs, ws),
    }


def evaluate(model, enc, image):
    """The release's "eval" forward: encoder, depth, semantic and instance heads."""
    feats = enc(image)
    depth, _ = model.depth_head(feats)
    probs = model.semantic_head(feats)
    center, offset, _ = model.instance_head(feats)
    return depth, probs, center, offset


def release_iteration(student, ema, optimizer, x, gen, counter):
    """One frame as the release computes it (scripts/adapt_codeps.py + CodepsNet.adapt)."""
    enc = counter(student.backbone_po_depth)
    ema_enc = counter(ema.backbone_po_depth)
    mix_targets = torch.cat([x["online"][0], x["replay"][0][:1]])  # online first, then a replay
    with torch.no_grad():  # EMA evaluation of the online frame, EMA pseudo-labels of the mix
        evaluate(ema, ema_enc, x["online"][0])
        _, pseudo_probs, _, _ = evaluate(ema, ema_enc, mix_targets)
    # the student's evaluation of the mix targets (instance labels), with autograd on as there
    _, _, center, offset = evaluate(student, enc, mix_targets)
    center, offset = center.detach(), offset.detach()

    train_mode(student)
    optimizer.zero_grad()
    feats = {key: [enc(f) for f in x[key]] for key in ("online", "source", "replay", "augmented")}
    mixed, mask = cut_mix(x["source"][0], mix_targets, gen)
    mix_labels = mixed_labels(pseudo_probs, x["source_labels"], mask)
    feats_mix = enc(mixed)
    student.instance_head(feats["online"][0])
    student.instance_head(feats["source"][0])
    student.semantic_head(feats["online"][0])
    sem_mix = bootstrapped_ce(student.semantic_head(feats_mix), mix_labels,
                              torch.ones(mix_labels.shape))
    sem_src = bootstrapped_ce(student.semantic_head(feats["source"][0]), x["source_labels"],
                              x["source_weights"])
    recon, smooth, count = 0.0, 0.0, 0
    for key in ("source", "online", "replay"):
        r, s, poses = depth_losses(student, x[key], feats[key][0], x[key + "_k"], gen)
        n = x[key][0].shape[0]
        recon, smooth, count = recon + r * n, smooth + s * n, count + n
        if key == "online":  # the release's moving-car check reads the translations
            (poses[0][0, :3, 3].norm() + poses[1][0, :3, 3].norm()).item()
    loss = (WEIGHTS["recon"] * recon / count + WEIGHTS["smooth"] * smooth / count
            + WEIGHTS["semantic_source"] * sem_src + WEIGHTS["semantic_mix"] * sem_mix)
    loss.backward()
    optimizer.step()
    ema_update(ema, student)
    return loss.item()


def lean_iteration(student, ema, optimizer, x, gen, counter):
    """One frame computed once per image: two batched encoder passes over the 7 used images."""
    enc = counter(student.backbone_po_depth)
    n_online, n_replay = x["online"][0].shape[0], x["replay"][0].shape[0]
    mix_targets = torch.cat([x["online"][0], x["replay"][0][:1]])
    train_mode(student)
    optimizer.zero_grad()
    with torch.no_grad():
        feats_t = enc(torch.cat([x["online"][0], x["replay"][0]]))  # encoder frozen: shared
        # EMA semantics of the online frame and the mix targets (rows 0 and 1 of feats_t)
        pseudo_probs = ema.semantic_head([f[:2] for f in feats_t])
        center, offset, _ = student.instance_head([f[:1] for f in feats_t])  # frozen: shared
        mixed, mask = cut_mix(x["source"][0], mix_targets, gen)
        feats_s = enc(torch.cat([x["source"][0], mixed]))
    mix_labels = mixed_labels(pseudo_probs, x["source_labels"], mask)
    n_src = x["source"][0].shape[0]
    probs = student.semantic_head(feats_s)
    sem_src = bootstrapped_ce(probs[:n_src], x["source_labels"], x["source_weights"])
    sem_mix = bootstrapped_ce(probs[n_src:], mix_labels, torch.ones(mix_labels.shape))
    target = tuple(torch.cat([a, b]) for a, b in zip(x["online"], x["replay"]))
    k_t = torch.cat([x["online_k"], x["replay_k"]])
    r_t, s_t, _ = depth_losses(student, target, feats_t, k_t, gen)
    r_s, s_s, _ = depth_losses(student, x["source"], [f[:n_src] for f in feats_s], x["source_k"], gen)
    n_t = n_online + n_replay
    count = n_t + n_src
    loss = (WEIGHTS["recon"] * (r_t * n_t + r_s * n_src) / count
            + WEIGHTS["smooth"] * (s_t * n_t + s_s * n_src) / count
            + WEIGHTS["semantic_source"] * sem_src + WEIGHTS["semantic_mix"] * sem_mix)
    loss.backward()
    optimizer.step()
    ema_update(ema, student)
    return loss.item()


class PassCounter:
    """Counts the encoder passes and images of an iteration: `counter(encoder)` is the encoder,
    counting."""

    def __init__(self):
        self.passes = 0
        self.images = 0

    def __call__(self, module):
        def run(x):
            self.passes += 1
            self.images += x.shape[0]
            return module(x)
        return run


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--target-size", type=parse_hw, default=(96, 352))
    ap.add_argument("--source-size", type=parse_hw, default=(128, 256))
    ap.add_argument("--encoder", type=int, default=101, choices=(18, 34, 50, 101))
    ap.add_argument("--lean", action="store_true", help="only the encoder passes the method needs")
    ap.add_argument("--iters", type=int, default=3, help="timed frames after warm-up")
    ap.add_argument("--warmup", type=int, default=1)
    ap.add_argument("--threads", type=int, default=2, help="torch.set_num_threads")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    torch.manual_seed(args.seed)
    gen = torch.Generator().manual_seed(args.seed)
    student, ema, optimizer = make_models(args.encoder)
    train_mode(student)
    iteration = lean_iteration if args.lean else release_iteration

    times, losses, passes, images = [], [], [], []
    for i in range(args.warmup + args.iters):
        x = random_frame(gen, args.target_size, args.source_size)
        counter = PassCounter()
        t = time.perf_counter()
        losses.append(iteration(student, ema, optimizer, x, gen, counter))
        elapsed = time.perf_counter() - t
        passes.append(counter.passes)
        images.append(counter.images)
        if i >= args.warmup:
            times.append(elapsed)
    median = statistics.median(times)
    result = {
        "program": "torch", "workload": "lean" if args.lean else "release",
        "target_size": list(args.target_size), "source_size": list(args.source_size),
        "encoder": args.encoder, "threads": torch.get_num_threads(), "torch": torch.__version__,
        "platform": platform.processor() or platform.machine(), "cpu_count": os.cpu_count(),
        "iters": len(times), "warmup": args.warmup, "median_s": median, "min_s": min(times),
        "max_s": max(times), "times_s": times, "frames_per_s": 1.0 / median,
        "peak_rss_gb": peak_rss_gb(), "encoder_passes": passes[-1], "encoder_images": images[-1],
        "loss_finite": all(map(lambda v: v == v and abs(v) != float("inf"), losses)),
        "load_avg": list(os.getloadavg()), "glibc_tunables": os.environ.get("GLIBC_TUNABLES", ""),
    }
    print(json.dumps(result, indent=1), flush=True)
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(result, indent=1) + "\n")
    return result


if __name__ == "__main__":
    main()
