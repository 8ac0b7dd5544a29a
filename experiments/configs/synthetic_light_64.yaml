# The 64-pixel demo model on a target that differs from the source in light only (sun, sky, haze,
# tone curve, colour grading: `source+target.light`), the part of the domain gap that CoDEPS's
# histogram-matched mixing closes, with the source replay left in its own colours: the one setting
# of the README's one-factor study where the paper's claim held on both streams tried (P1 and P2
# mIoU and AbsRel ahead of only source, P3 within 1 mIoU). Not the release's default: the release
# (and `adapt.histogram_matching: true`, the default) matches the source replay to the online frame,
# which on this domain costs 6-9 source mIoU points. Use the 2000-step model of the README
# (`pretrain --config synthetic_demo_64.yaml`, then `--init` it for 1500 more steps).
base: synthetic_midway_64.yaml
target: {kind: synthetic, domain: source+target.light, split: train, num_frames: 300, height: 64, width: 128, seed: 0}
adapt: {histogram_matching: false}
