# Baseline/ablation 'dacs_classmix' of the paper's tables: the same engine, a different configuration.
base: ../cityscapes_to_kitti360.yaml
method: dacs_classmix
adapt: {mixing: {mode: classmix}}
