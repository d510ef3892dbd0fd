#!/usr/bin/env bash
# Reproducibly makes the benchmark's detector bundles: real bundles of every kind (the paper's six,
# the envelope, phase-conditioned novelty, the plan and force forecasts: the two that read the
# policy's planned chunk, plan_steps 8; the progress lag, also scored as the rate) and the
# combinations force_forecast OR envelope and OR the CNN ensemble, trained briefly (quality is
# irrelevant to speed; shapes are what matter: obs 25, act 7, horizon 200), calibrated on held-out
# demonstrations, plus a 200-episode test set for ScoreEpisodes. 40 calibration demonstrations: a
# combination's alpha/2 = 0.05 needs 19 conformal episodes. The kinds that learn only from policy
# rollouts (progress_lag) learn from 20 rollouts of a diffusion policy trained for 50 iterations on
# the same demonstrations: a poor policy, but its rollouts record the signals these kinds read.
#
#   bench/make_bench_bundles.sh [OUT_DIR]      (default bench/out)
#
# Idempotent: skips what already exists (delete OUT_DIR to start over).
set -euo pipefail
cd "$(dirname "$0")/.."
OUT=${1:-bench/out}
PY=${PYTHON:-.venv/bin/python}
EPOCHS_SCALE=${BENCH_EPOCHS_SCALE:-0.02}
mkdir -p "$OUT"
# the kinds that train on demonstrations alone, and those that need policy rollouts besides
{ read -r KINDS; read -r ROLLOUT_KINDS; } < <("$PY" -c "from policystop.detectors import DETECTORS
for rollouts in (False, True):
    print(' '.join(k for k, d in DETECTORS.items() if d.requires_dynamics == rollouts))")
if [ ! -d "$OUT/demos.zarr" ]; then
  "$PY" -m policystop.cli collect --task feeding --episodes 50 --out "$OUT/demos.zarr" --seed-start 0
fi
if [ ! -d "$OUT/calib.zarr" ]; then
  "$PY" -m policystop.cli collect --task feeding --episodes 40 --out "$OUT/calib.zarr" --seed-start 1000
fi
if [ ! -f "$OUT/models/.done" ]; then
  rm -rf "$OUT/models"
  "$PY" -m policystop.cli train-detectors --data "$OUT/demos.zarr" --kinds "${KINDS// /,}" --out "$OUT/models" \
      --seed 0 --epochs-scale "$EPOCHS_SCALE"
  "$PY" -m policystop.cli calibrate --bundles "$OUT/models" --episodes "$OUT/calib.zarr" \
      --source demonstrations --alpha 0.1
  touch "$OUT/models/.done"
fi
if [ ! -f "$OUT/policy.pt" ]; then
  "$PY" -m policystop.cli train-policy --data "$OUT/demos.zarr" --out "$OUT/policy.pt" \
      --iters 50 --seed 0
fi
if [ ! -d "$OUT/rollouts.zarr" ]; then
  rm -rf "$OUT/rollouts.zarr.tmp"
  "$PY" -m policystop.cli rollout --policy "$OUT/policy.pt" --episodes 20 --seed-start 300000 \
      --out "$OUT/rollouts.zarr.tmp"
  mv "$OUT/rollouts.zarr.tmp" "$OUT/rollouts.zarr"
fi
# An OUT_DIR made before a kind existed gets it alone, trained and calibrated as above (same data,
# seed and split), the other bundles kept; each is built beside the models and moved in only once
# calibrated, so that an interrupted run leaves no uncalibrated bundle to skip next time.
for kind in $KINDS $ROLLOUT_KINDS; do
  [ -d "$OUT/models/$kind" ] && continue
  dynamics=()
  [[ " $ROLLOUT_KINDS " == *" $kind "* ]] && dynamics=(--dynamics "$OUT/rollouts.zarr")
  rm -rf "$OUT/$kind.tmp"
  "$PY" -m policystop.cli train-detectors --data "$OUT/demos.zarr" --kinds "$kind" \
      --out "$OUT/$kind.tmp" --seed 0 --epochs-scale "$EPOCHS_SCALE" "${dynamics[@]}"
  "$PY" -m policystop.cli calibrate --bundles "$OUT/$kind.tmp/$kind" \
      --episodes "$OUT/calib.zarr" --source demonstrations --alpha 0.1
  mv "$OUT/$kind.tmp/$kind" "$OUT/models/$kind"
  rmdir "$OUT/$kind.tmp"
done
# progress_lag scored as the rate since the task began (Bed Bathing's preset setting, read from the
# presets), the same data and seed: its cost beside the lag's
if [ ! -d "$OUT/models/progress_lag_rate" ]; then
  rate_config=$("$PY" -c "import json; from policystop.benchmark.presets import DETECTOR_OVERRIDES as o
print(json.dumps(o['bed_bathing']['progress_lag']))")
  rm -rf "$OUT/progress_lag_rate.tmp"
  "$PY" -m policystop.cli train-detectors --data "$OUT/demos.zarr" --kinds progress_lag \
      --out "$OUT/progress_lag_rate.tmp" --seed 0 --epochs-scale "$EPOCHS_SCALE" \
      --dynamics "$OUT/rollouts.zarr" --config "$rate_config"
  "$PY" -m policystop.cli calibrate --bundles "$OUT/progress_lag_rate.tmp/progress_lag" \
      --episodes "$OUT/calib.zarr" --source demonstrations --alpha 0.1
  mv "$OUT/progress_lag_rate.tmp/progress_lag" "$OUT/models/progress_lag_rate"
  rmdir "$OUT/progress_lag_rate.tmp"
fi
# The served combinations: the force forecast OR the envelope (every task), OR the CNN ensemble
# (the presets' on Arm Manipulation; here on the same Feeding bundles, for its cost)
for partner in envelope cnn_ensemble; do
  combination=force_forecast_or_$partner
  [ -d "$OUT/models/$combination" ] && continue
  rm -rf "$OUT/$combination.tmp"
  "$PY" -m policystop.cli combine --detector "$OUT/models/force_forecast" \
      --partner "$OUT/models/$partner" --out "$OUT/$combination.tmp"
  "$PY" -m policystop.cli calibrate --bundles "$OUT/$combination.tmp" --episodes "$OUT/calib.zarr" \
      --source demonstrations --alpha 0.1
  mv "$OUT/$combination.tmp" "$OUT/models/$combination"
done
echo "bundles in $OUT/models"
