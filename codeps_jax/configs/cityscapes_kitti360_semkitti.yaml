# Two-stage run S -> T1 -> T2: Cityscapes -> KITTI-360 -> SemanticKITTI-DVPS, buffers and state
# carried from T1 into T2, EMA alpha 0.9 then 0.7 (the release's two-stage settings).
base: cityscapes_to_kitti360.yaml
stages:
  - target: {kind: kitti360, root: data/kitti360, sequence: 2013_05_28_drive_0000_sync, domain: kitti360, height: 384, width: 1408}
    ema_alpha: 0.9
  - target: {kind: semkitti_dvps, root: data/semkitti-dvps, split: val, domain: semkitti, height: 384, width: 1280}
    ema_alpha: 0.7
