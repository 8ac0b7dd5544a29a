# Pretraining on Cityscapes as in the release: ResNet-101 encoder, ResNet-18 pose network, Adam
# 1e-4, batch 6, colour jitter + flips, 512x1024. Point `source.root` at your Cityscapes folder
# (leftImg8bit_sequence, gtFine, camera, disparity_sequence). Unlike the release, no thing-mask
# branch is trained (the release: weight 0.5); `model.thing_mask` builds it only to hold converted
# weights.
method: pretrain
model: {encoder_depth: 101, pose_encoder_depth: 18}
source: {kind: cityscapes, root: data/cityscapes, split: train, height: 512, width: 1024}
source_val: {kind: cityscapes, root: data/cityscapes, split: val, height: 512, width: 1024}
pretrain:
  steps: 100000
  batch_size: 6
  lr: 0.0001
  loss_weights: {depth_recon: 10, depth_smooth: 0.001, semantic: 1, center: 20, offset: 0.1}
  color_jitter: {brightness: 0.2, contrast: 0.2, saturation: 0.2, hue: 0.1}
  flip: true
