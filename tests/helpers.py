"""Test data shared by several test files (imported by them; tests never import each other):
random labelled source buffers, the fixed-shape batches of the adaptation step, and the stand-in
networks (with their train state) that steps compile quickly on."""

import jax
import jax.numpy as jnp
import numpy as np

from codeps_jax.method.state import create_train_state
from codeps_jax.online.batches import source_spec
from codeps_jax.online.buffers import SourceBuffer

# The shared step's sizes (conftest's adapt_step_tiny): target and source frames.
HT, WT, HS, WS = 32, 96, 32, 64
K_T = np.array([37.0, 37.0, 47.5, 20.0], np.float32)
K_S = np.array([70.0, 70.0, 31.5, 15.5], np.float32)


def random_source(rng, hw=(32, 64), n=3):
    """A source buffer of `n` random labelled triplets."""
    buf = SourceBuffer(source_spec(hw), n, seed=0)
    for _ in range(n):
        buf.add({"frames": rng.integers(0, 256, (3, *hw, 3), dtype=np.uint8),
                 "intrinsics": np.array([70, 70, 32, 16], np.float32),
                 "semantic": rng.integers(0, 14, hw).astype(np.uint8),
                 "semantic_weights": np.ones(hw, np.float32)})
    return buf


def panning_frames(rng, n, h, w):
    """uint8 [n, 3, h, w, 3]: random triplets of a camera panning sideways by a pixel a frame."""
    base = rng.integers(0, 256, (n, 1, h, w, 3), dtype=np.uint8)
    shift = np.roll(base, 1, axis=3), base, np.roll(base, -1, axis=3)
    return np.concatenate(shift, axis=1)


def make_batch(rng, *, valid=(1.0, 0.0)):
    """One adaptation batch at the shared step's sizes: the online triplet, two target-replay
    slots (`valid` their weights) and two labelled source-replay triplets."""
    return {
        "online": panning_frames(rng, 1, HT, WT)[0], "online_k": K_T,
        "target": panning_frames(rng, 2, HT, WT), "target_k": np.stack([K_T, K_T]),
        "target_valid": np.array(valid, np.float32),
        "source": panning_frames(rng, 2, HS, WS), "source_k": np.stack([K_S, K_S]),
        "source_semantic": rng.integers(0, 14, (2, HS, WS)).astype(np.uint8),
        "source_weights": np.ones((2, HS, WS), np.float32),
    }


class FixedNet:
    """A stand-in for CoDEPSNet with its functions: the features are the images, depth (a ramp)
    and camera motion are set by its parameters. Steps built on it compile quickly and show which images reach
    the losses and the mixes."""

    def encode(self, params, batch_stats, images, *, train):
        return (images * params["w"],), batch_stats

    def depth(self, params, features):
        b, h, w = features[0].shape[:3]
        ramp = jnp.linspace(0.1, 0.3, h)[:, None, None]  # nearer towards the bottom
        disp = jnp.broadcast_to(ramp, (b, h, w, 1)) + params["b"]
        return disp, 1.0 / (0.01 + 9.99 * disp)

    def semantics(self, params, features):
        return jnp.zeros(features[0].shape[:3] + (14,)) + params["b"]

    def instances(self, params, batch_stats, features, *, train):
        zeros = jnp.zeros(features[0].shape[:3] + (1,)) + params["b"]
        return {"center": zeros, "offset": jnp.concatenate([zeros, zeros], -1)}, batch_stats

    def poses(self, params, batch_stats, prev, cur, nxt, *, train):
        t = params["pose_head"]["t"]
        to_next = jnp.broadcast_to(jnp.eye(4), (cur.shape[0], 4, 4)).at[:, :3, 3].set(t)
        return (to_next.at[:, :3, 3].set(-t), to_next), batch_stats


class BatchStatNet(FixedNet):
    """FixedNet whose training-mode encoder subtracts its batch's mean image (and keeps it as its
    batch statistic, as BatchNorm), and whose disparity depends on the features."""

    STATS = ("encoder", "pose_encoder", "depth_head", "pose_head", "semantic_head",
             "instance_head")

    def encode(self, params, batch_stats, images, *, train):
        if not train:
            return (images * params["w"],), batch_stats
        mean = jnp.mean(images, axis=(0, 1, 2))
        return ((images - mean) * params["w"],), {"mean": mean}

    def depth(self, params, features):
        disp, _ = super().depth(params, features)
        disp = disp + 0.05 * jnp.tanh(jnp.mean(features[0], -1, keepdims=True))
        return disp, 1.0 / (0.01 + 9.99 * disp)


def fixed_state(tx, trainable, batch_stat=False):
    """The TrainState of FixedNet's parameters (BatchStatNet's with `batch_stat`): no motion, a
    small camera translation; `trainable` the modules the optimizer updates."""
    params = {"encoder": {"w": jnp.ones(())}, "pose_encoder": {"w": jnp.zeros(())},
              "depth_head": {"b": jnp.zeros(())}, "pose_head": {"t": jnp.array([0.02, 0.0, 0.05])},
              "semantic_head": {"b": jnp.zeros(14)}, "instance_head": {"b": jnp.zeros(())}}
    stats = {m: {} for m in ("encoder", "pose_encoder", "pose_head", "instance_head")}
    if batch_stat:  # BatchStatNet's
        stats["encoder"] = {"mean": jnp.zeros(3)}
    return create_train_state({"params": params, "batch_stats": stats}, tx=tx,
                              trainable=trainable, key=jax.random.PRNGKey(1), motion_window=4)
