# The 64-pixel demo with the 'midway' target (the synthetic domain halfway from source to target):
# a domain gap like the paper's, where "only source" keeps 62-69 % of its source-val mIoU on the
# target (KITTI-360 in the paper: 63-71 %), instead of the 36-38 % of the demo's target. Pretraining
# is the same as synthetic_demo_64.yaml's (source only), so its checkpoint can be reused.
base: synthetic_demo_64.yaml
target: {kind: synthetic, domain: midway, split: train, num_frames: 82, height: 64, width: 192, seed: 0}
