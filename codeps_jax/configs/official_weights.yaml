# Adapting the converted official weights (codeps-jax convert cityscapes_pretrain.pth ...):
# the release trains its semantic head through a double softmax and computes the photometric
# loss on ImageNet-normalised images and the instance losses unweighted; reproduce it exactly.
base: cityscapes_to_kitti360.yaml
losses:
  semantic_loss: {on_probabilities: true}
  photometric: {on_normalized: true}
  instance_loss: {weighted: false}
