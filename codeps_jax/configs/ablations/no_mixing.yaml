# Baseline/ablation 'no_mixing' of the paper's tables: the same engine, a different configuration.
base: ../cityscapes_to_kitti360.yaml
method: no_mixing
adapt: {mixing: {mode: none}}
