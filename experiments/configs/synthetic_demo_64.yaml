# The first demo (synthetic_kitti_32.yaml) at twice the image height (source 64x128, target 64x224): the experiment that tests
# whether the demo's 32-pixel-high images are what keeps self-supervised depth from adapting.
# ~45 min for pretrain + two adapt runs on the 2-core CPU. Results in the README's demo section.
base: synthetic_kitti_32.yaml
source: {kind: synthetic, domain: source, split: train, num_frames: 300, height: 64, width: 128, seed: 0}
source_val: {kind: synthetic, domain: source, split: val, num_frames: 32, height: 64, width: 128, seed: 0}
target: {kind: synthetic, domain: target, split: train, num_frames: 82, height: 64, width: 224, seed: 0}
losses: {instance_loss: {sigma: 4.0}}
