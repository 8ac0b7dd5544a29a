#!/usr/bin/env bash
# The studies behind docs/claims.md: every arm on five target streams (world seeds 0-4), paired
# with only source stream by stream. Run from the repository root; OUT (default runs/claims)
# holds one folder per study, and a study run again reuses its finished runs, so this script
# continues where it was stopped. The pretrained model is the demo's (cached in ~/.cache/codeps_jax).
set -euo pipefail
OUT=${OUT:-runs/claims}
SEEDS=${SEEDS:-5}
study() { codeps-jax study --seeds "$SEEDS" "$@"; }
NO_HM="no_hm=adapt.histogram_matching=false adapt.mixing.histogram_matching=false"
NO_HM_REPLAY="no_hm_replay=adapt.histogram_matching=false"
OWN="own_colours=adapt.unmatched_source_replay=1"
NO_MIX_LOSS="no_mix_loss=adapt.loss_weights.semantic_mix=0"
NO_SOURCE_CE="no_source_ce=adapt.loss_weights.semantic_source=0"
KITTI=(--set target.domain=target --set target.width=128)
light=(--arm codeps --arm "$NO_HM" --arm "$NO_HM_REPLAY" --arm "$OWN" --arm "$NO_MIX_LOSS"
       --arm online_only --arm target_replay)
more=(--arm "no_target_replay=adapt.batch.target_replay=0" --arm random_sampling
      --arm dacs_classmix --arm guda
      --arm "buffers_15_8=replay_buffer.source_size=15 replay_buffer.target_size=8"
      --arm "ema_0.9=adapt.ema.alpha=0.9")

# 1. The light-only target (the demo's): Table I, Table III protocol 3, Table II, the causes.
study "${light[@]}" --out "$OUT/light"
# 2. The KITTI-like target (camera, light, layout, texture).
study "${KITTI[@]}" --arm codeps --arm "$NO_HM" --arm "$OWN" --arm "$NO_MIX_LOSS" \
      --arm online_only --arm target_replay --out "$OUT/kitti"
# 3. Rounding alone: XLA's LLVM level 1 instead of 3 (another pretrained model too, so a cache of
# its own): how far the demo's means move against their intervals.
XLA_FLAGS=--xla_backend_optimization_level=1 \
  study --arm codeps --cache "$OUT/cache_llvm1" --out "$OUT/light_llvm1"
# 4. A second pretraining (seed 1): how much of the spread the pretraining adds. Its runs go
# into the light study's folder (seed 0's are reused from there); its table is kept apart.
study --arm codeps --pretrain-seeds 0,1 --out "$OUT/light"
mkdir -p "$OUT/light_pretrain" && cp "$OUT"/light/{study.json,table.md,study.png} "$OUT/light_pretrain/"
# 5. Table III's other rows and baselines, Table V's buffers, the EMA against the stream length
# (this also writes the light study's whole table again, every earlier run reused).
study "${light[@]}" "${more[@]}" --out "$OUT/light"
# 6. S -> T1 -> T2 (Table VII): the source kept after two targets.
study --config experiments/configs/synthetic_two_targets.yaml --arm codeps \
      --stream-set "stages=[{target: {kind: synthetic, domain: source+target.light, split: train, num_frames: 82, height: 32, width: 64, seed: {}}, ema_alpha: 0.9}, {target: {kind: synthetic, domain: source+dusk.light, split: train, num_frames: 82, height: 32, width: 64, seed: {}}, ema_alpha: 0.7}]" \
      --out "$OUT/two_targets"
# 7. The update fraction with intervals (docs/camera_rate.md) on the demo's stream: its study
# folder is the light study's, so only source and every frame are reused; then the light study's
# table is written again (every run reused).
mkdir -p "$OUT/camera_rate" && ln -sfn ../light "$OUT/camera_rate/demo"
python experiments/camera_rate_study.py --seeds "$SEEDS" --streams demo --out "$OUT/camera_rate" \
    --runs codeps,every_2,every_4,adaptive_50,adaptive_25
study "${light[@]}" "${more[@]}" --out "$OUT/light"
# 8. What the semantic head learns from on the KITTI-like target: the mixes alone (no source CE).
study "${KITTI[@]}" --arm codeps --arm "$NO_HM" --arm "$OWN" --arm "$NO_MIX_LOSS" \
      --arm online_only --arm target_replay --arm "$NO_SOURCE_CE" --out "$OUT/kitti"
