# Baseline/ablation 'only_source' of the paper's tables: the same engine, a different configuration.
base: ../cityscapes_to_kitti360.yaml
method: only_source
adapt: {updates: false}
