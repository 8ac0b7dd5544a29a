# Baseline/ablation 'online_only' of the paper's tables: the same engine, a different configuration.
base: ../cityscapes_to_kitti360.yaml
method: online_only
adapt: {batch: {target_replay: 0, source_replay: 0, mixed: 0}}
