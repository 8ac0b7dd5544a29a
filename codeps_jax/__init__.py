"""codeps_jax: CoDEPS (online continual learning for depth and panoptic segmentation) in JAX."""

__version__ = "0.1.0"
