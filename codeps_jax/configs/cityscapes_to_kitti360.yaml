# The paper's main setting: Cityscapes -> KITTI-360, online adaptation with 300 + 300 replay
# frames, rare class sampling (T = 0.01), diversity sampling (0.95), EMA 0.99, cut-mix 2x4 grid
# with 2 pasted cells, one update per frame. Set target.sequence to the drive to adapt on.
base: cityscapes_pretrain.yaml
method: codeps
target: {kind: kitti360, root: data/kitti360, sequence: 2013_05_28_drive_0000_sync, height: 384, width: 1408}
adapt:
  lr: 0.0001
  batch: {target_replay: 2, source_replay: 2, mixed: 2}
  loss_weights: {depth_recon: 10, depth_smooth: 0.001, semantic_source: 1, semantic_mix: 1}
  trainable: {encoder: false, pose_encoder: true, depth_head: true, pose_head: true, semantic_head: true, instance_head: false}
  ema: {alpha: 0.99, modules: [semantic_head]}
  mixing: {mode: cutmix, rows: 2, cols: 4, num_cells: 2}
  motion_gate: {enabled: true, window: 300, factor: 10}
  adapt_fraction: 0.7
  checkpoint_every: 50
replay_buffer: {source_size: 300, target_size: 300, source_sampling: rcs, target_sampling: diversity, temperature: 0.01, similarity_threshold: 0.95}
