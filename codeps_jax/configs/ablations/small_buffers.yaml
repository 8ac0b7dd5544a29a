# Baseline/ablation 'small_buffers' of the paper's tables: the same engine, a different configuration.
base: ../cityscapes_to_kitti360.yaml
method: small_buffers
replay_buffer: {source_size: 100, target_size: 100}
