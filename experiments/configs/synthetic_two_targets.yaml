# S -> T1 -> T2 on the synthetic world (the paper's Table VII setting: EMA 0.9, then 0.7): the
# demo's source and model, the demo's target (the source's streets in the KITTI-like light), then
# the same streets at dusk. Both targets keep the source's camera, so one update step serves both
# stages. The studies set each stage's world seed (see experiments/claims.sh).
base: ../../codeps_jax/configs/synthetic_demo.yaml
stages:
  - target: {kind: synthetic, domain: source+target.light, split: train, num_frames: 82, height: 32, width: 64, seed: 0}
    ema_alpha: 0.9
  - target: {kind: synthetic, domain: source+dusk.light, split: train, num_frames: 82, height: 32, width: 64, seed: 0}
    ema_alpha: 0.7
