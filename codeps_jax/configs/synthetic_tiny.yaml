# Tiny end-to-end config on the embedded synthetic world (ResNet-18, ~32x96 images, a few dozen
# frames). `pretrain` and `adapt` are sized for the tests' CPU budget; the
# end-to-end and fault-tolerance tests use it.
method: codeps
seed: 0
model: {encoder_depth: 18, pose_encoder_depth: 18}
source: {kind: synthetic, domain: source, split: train, num_frames: 40, height: 32, width: 64, seed: 0}
source_val: {kind: synthetic, domain: source, split: val, num_frames: 8, height: 32, width: 64, seed: 0}
target: {kind: synthetic, domain: target, split: train, num_frames: 24, height: 32, width: 96, seed: 0}
pretrain: {steps: 30, batch_size: 4, lr: 0.0005, log_every: 10}
adapt:
  checkpoint_every: 5
  log_every: 5
  motion_gate: {window: 10}
replay_buffer: {source_size: 12, target_size: 6}
eval: {top_k: 32}
