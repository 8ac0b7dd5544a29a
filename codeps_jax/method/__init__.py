"""The method as pure, jit-able functions: cameras and view synthesis (`geometry`), the image
operations of the mixing (`image_ops`), the losses, panoptic targets and fusion (`panoptic`), the
train state (`state`) and the jitted steps: prediction, one online adaptation update, the
pretraining (`prediction`, `adaptation`, `pretraining`)."""
