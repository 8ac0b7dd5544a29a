"""The synthetic world's camera path: forward driving with sway, yaw and complete stops."""

from __future__ import annotations

import numpy as np

from codeps_jax.data.synthetic.styles import DomainStyle


def camera_trajectory(style: DomainStyle, num_frames: int, rng: np.random.Generator) -> np.ndarray:
    """Camera-to-world poses [N, 4, 4]: forward driving with sway, yaw and complete stops."""
    speeds = np.empty(num_frames, np.float64)
    phase = rng.uniform(0, 2 * np.pi)
    stop_left, ramp = 0, 0.0
    for f in range(num_frames):
        if stop_left == 0 and f > 2 and rng.random() < style.stop_rate / 100.0:
            stop_left = int(rng.integers(4, 11))
        base = style.speed * (1.0 + 0.25 * np.sin(2 * np.pi * f / 60.0 + phase))
        if stop_left > 0:
            stop_left -= 1
            ramp = 0.0
            speeds[f] = 0.0          # exactly zero motion while stopped
        else:
            ramp = min(1.0, ramp + 0.34)
            speeds[f] = base * ramp
    speeds[0] = 0.0
    dist = np.cumsum(speeds)        # travelled distance per frame
    yaw_amp, yaw_len = np.deg2rad(rng.uniform(1.0, 3.0)), rng.uniform(50.0, 90.0)
    sway_amp, sway_len = rng.uniform(0.15, 0.4), rng.uniform(35.0, 70.0)
    p1, p2 = rng.uniform(0, 2 * np.pi, 2)
    poses = np.zeros((num_frames, 4, 4), np.float64)
    pitch = np.deg2rad(style.pitch_deg)
    # Pitch about the camera x axis: positive pitch_deg tilts the optical axis down (+Y world):
    # rx @ (0, 0, 1) = (0, sin, cos).
    rx = np.array([[1, 0, 0], [0, np.cos(pitch), np.sin(pitch)], [0, -np.sin(pitch), np.cos(pitch)]])
    for f, s in enumerate(dist):
        yaw = yaw_amp * np.sin(2 * np.pi * s / yaw_len + p1)
        ry = np.array([[np.cos(yaw), 0, np.sin(yaw)], [0, 1, 0], [-np.sin(yaw), 0, np.cos(yaw)]])
        poses[f, :3, :3] = ry @ rx
        poses[f, :3, 3] = (style.lane_x + sway_amp * np.sin(2 * np.pi * s / sway_len + p2),
                           -style.cam_height, s)
        poses[f, 3, 3] = 1.0
    return poses
