# The first demo (until the warm-started one of synthetic_demo.yaml): a source like Cityscapes
# (2:1, neutral daylight, dense city) and a target like KITTI-360 (3.7:1 in the real data, wide
# field of view, warm light, more vegetation and terrain), with the paper's pretraining only
# (self-supervised depth from random weights). Sized to finish on a 2-core CPU in minutes:
# ResNet-18, small images, a short pretraining; the method's settings are the paper's, buffers
# scaled to the stream. The 32-pixel experiments of docs/notes/synthetic_study.md used it; on it CoDEPS
# is behind "only source" (`codeps-jax demo --config experiments/configs/synthetic_kitti_32.yaml`).
method: codeps
seed: 0
model: {encoder_depth: 18, pose_encoder_depth: 18}
source: {kind: synthetic, domain: source, split: train, num_frames: 300, height: 32, width: 64, seed: 0}
source_val: {kind: synthetic, domain: source, split: val, num_frames: 32, height: 32, width: 64, seed: 0}
target: {kind: synthetic, domain: target, split: train, num_frames: 82, height: 32, width: 128, seed: 0}
losses: {instance_loss: {sigma: 2.0}}
pretrain: {steps: 500, batch_size: 6, lr: 0.0005, log_every: 25}
adapt:
  lr: 0.0001
  checkpoint_every: 1000
  log_every: 5
  motion_gate: {window: 20}
replay_buffer: {source_size: 60, target_size: 30}
eval: {top_k: 64}
