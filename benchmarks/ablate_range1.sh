#!/usr/bin/env bash
# The range-1 ablation: each variant trains 800 steps at batch 8 (seed 0) from scratch, then eval.py
# scores its last step on the cpu test split with one fixed set of +-1.5 m / +-20 deg decalibrations.
# Run from the repository root:   bash benchmarks/ablate_range1.sh [RUN_DIR] [VARIANT ...]
# Re-running resumes: train.py continues each workdir exactly, a finished evaluation is skipped.
# The table:  python benchmarks/ablation_table.py NAME:RUN_DIR/abl_NAME=RUN_DIR/eval_abl_NAME ...
set -u
R=${1:-$HOME/lccnet_runs}; shift || true
mkdir -p "$R"
CSV=$R/test_decalibrations_1.5m_20deg.csv
# Every variant starts from the original's recipe (configs/common.py: use_paper_recipe), pinned here so that the
# table does not move with the defaults; a later flag overrides an earlier one.
PAPER="--config.data.resample=original --config.loss.point_cloud_weight=0.5 --config.range.rotation_warmup_steps=0"
AA=--config.data.resample=antialias
declare -A VARIANTS=(
  [base]=""
  [aa]="$AA"
  [aa_nopc]="$AA --config.loss.point_cloud_weight=0.0"
  [aa_lr]="$AA --config.optim.learning_rate=1e-3 --config.optim.schedule=cosine --config.optim.warmup_steps=50"
  [aa_rotwarm]="$AA --config.range.rotation_warmup_steps=400"
  [aa_wide]="$AA --config.model.input_hw=(128,416)"
  [aa_fs16]="$AA --config.model.feature_stride=16"
  [aa_nopc_lr]="$AA --config.loss.point_cloud_weight=0.0 --config.optim.learning_rate=1e-3 --config.optim.schedule=cosine --config.optim.warmup_steps=50"
  [aa_nopc_rotwarm]="$AA --config.loss.point_cloud_weight=0.0 --config.range.rotation_warmup_steps=400"
)
ORDER=(base aa aa_nopc aa_lr aa_rotwarm aa_wide aa_fs16 aa_nopc_lr aa_nopc_rotwarm)
[ $# -gt 0 ] && ORDER=("$@")
for name in "${ORDER[@]}"; do
  [ -v "VARIANTS[$name]" ] || { echo "unknown variant $name (known: ${!VARIANTS[*]})" >&2; exit 2; }
  echo "$(date -Is) start $name" >> "$R/ablate.log"
  # shellcheck disable=SC2086  # the variant's flags are words
  python train.py --config.workdir="$R/abl_$name" --config.train.steps=800 --config.train.time_limit_min=240 \
    --config.train.progress_bar=False $PAPER ${VARIANTS[$name]} >> "$R/abl_$name.log" 2>&1 || exit 1
  if [ ! -f "$R/eval_abl_$name/summary.json" ]; then
    python eval.py --checkpoints="$R/abl_$name" --step=latest --builder_config=cpu --split=test \
      --decalibration_csv="$CSV" --out_dir="$R/eval_abl_$name" --multi_frame_trials=0 --num_overlays=2 \
      --timing_repeats=0 >> "$R/eval_abl_$name.log" 2>&1 || exit 1
  fi
  echo "$(date -Is) done $name" >> "$R/ablate.log"
done
