# Baseline/ablation 'guda' of the paper's tables: the same engine, a different configuration.
base: ../cityscapes_to_kitti360.yaml
method: guda
adapt: {trainable: {encoder: true}, mixing: {mode: none}}
