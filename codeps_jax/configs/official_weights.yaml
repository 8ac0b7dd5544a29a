# Adapting the converted official weights (codeps-jax convert cityscapes_pretrain.pth ...) as the
# release does: every option that restores one of its behaviours (docs/differences.md) is set.
base: cityscapes_to_kitti360.yaml
losses:
  semantic_loss: {on_probabilities: true}  # CE on the head's softmax (a double softmax)
  photometric: {on_normalized: true}       # photometric loss on ImageNet-normalised images
  instance_loss: {weighted: false}         # centre/offset losses ignore their pixel weights
adapt:
  mixing:
    exact_cells: false          # cut-mix cells one pixel short, as the release slices them
    ignore_out_of_view: false   # black pixels and border-padded labels outside the view
eval:
  panoptic_ground_truth: release  # PQ ground truth fused from the ground-truth centres/offsets
