# Baseline/ablation 'target_replay' of the paper's tables: the same engine, a different configuration.
base: ../cityscapes_to_kitti360.yaml
method: target_replay
adapt: {batch: {source_replay: 0, mixed: 0}}
