# Cityscapes -> SemanticKITTI-DVPS (the published ViP-DeepLab layout or the release's re-layout).
# Sky is not labelled there, so it is left out of the averages.
base: cityscapes_to_kitti360.yaml
target: {kind: semkitti_dvps, root: data/semkitti-dvps, split: val, height: 384, width: 1280}
eval: {exclude_classes: [sky]}
