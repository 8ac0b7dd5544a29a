# Baseline/ablation 'random_sampling' of the paper's tables: the same engine, a different configuration.
base: ../cityscapes_to_kitti360.yaml
method: random_sampling
replay_buffer: {source_sampling: random, target_sampling: random}
