# The demo (`codeps-jax demo`): a source domain like Cityscapes (2:1, neutral daylight, dense city)
# and a target that differs from it in light: sun, sky, haze, tone curve and colour grading of the
# KITTI-360-like target (`source+target.light`, same camera and streets as the source). The gap
# that CoDEPS's histogram-matched mixing closes; with the target's camera as well, CoDEPS falls
# behind "only source" on this world (experiments/configs/synthetic_kitti_32.yaml,
# docs/notes/synthetic_study.md).
# Sized to finish on a laptop-class CPU: ResNet-18, 32-pixel-high images, a short pretraining;
# the method's settings are the paper's, buffers scaled to the stream.
#
# Not in the paper: the pretraining is warm-started. Its first 500 steps also fit the synthetic
# source's true depth and camera motion (there is no ImageNet download and no time for the
# thousands of self-supervised steps a network from random weights needs); the last 150 are the
# paper's pretraining (self-supervised depth + supervised panoptic), from a fresh optimizer, so
# that the model the adaptation starts from was last trained on the loss it adapts with. The
# adaptation itself is the paper's: no ground truth of the target is used.
method: codeps
seed: 0
model: {encoder_depth: 18, pose_encoder_depth: 18}
source: {kind: synthetic, domain: source, split: train, num_frames: 300, height: 32, width: 64, seed: 0}
source_val: {kind: synthetic, domain: source, split: val, num_frames: 32, height: 32, width: 64, seed: 0}
target: {kind: synthetic, domain: source+target.light, split: train, num_frames: 82, height: 32, width: 64, seed: 0}
losses: {instance_loss: {sigma: 2.0}}
pretrain:
  steps: 650
  supervised_steps: 500
  batch_size: 6
  lr: 0.0005
  log_every: 25
  loss_weights: {depth_supervised: 1.0, pose_supervised: 1.0}
adapt:
  lr: 0.0001
  checkpoint_every: 1000
  log_every: 5
  # The release's 300-frame window never fills on a 56-frame stream, so its gate would never act;
  # with 20 frames the gate is live from frame 21 (docs/differences.md).
  motion_gate: {window: 20}
replay_buffer: {source_size: 60, target_size: 30}
eval: {top_k: 64}
