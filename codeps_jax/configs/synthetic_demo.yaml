# The demo (`codeps-jax demo`): a source domain like Cityscapes (2:1, neutral daylight, dense
# city) and a target like KITTI-360 (3.7:1, wide field of view, warm light, more vegetation).
method: codeps
seed: 0
model: {encoder_depth: 18, pose_encoder_depth: 18}
source: {kind: synthetic, domain: source, split: train, num_frames: 400, height: 64, width: 128, seed: 0}
source_val: {kind: synthetic, domain: source, split: val, num_frames: 40, height: 64, width: 128, seed: 0}
target: {kind: synthetic, domain: target, split: train, num_frames: 120, height: 64, width: 224, seed: 0}
pretrain: {steps: 600, batch_size: 6, lr: 0.0005, log_every: 50}
adapt:
  lr: 0.0001
  checkpoint_every: 1000
  motion_gate: {window: 30}
replay_buffer: {source_size: 60, target_size: 30}
eval: {top_k: 64}
