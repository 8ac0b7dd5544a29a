# Diagnostic, not a method: the mixes paste the target's own labels instead of the EMA model's
# pseudo-labels (the target buffer keeps each frame's labels). An upper bound of what the
# cross-domain mixing can give on a labelled stream; the gap to CoDEPS is the cost of the
# pseudo-labels' errors (README, the demo section). Needs a target with semantic labels. Run it
# with experiments/ground_truth_mixing.py (the CLI's `adapt` would run plain CoDEPS on it).
base: ../../codeps_jax/configs/cityscapes_to_kitti360.yaml
method: ground_truth_mixing
