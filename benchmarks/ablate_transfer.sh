#!/usr/bin/env bash
# Does the network need the camera, and does it transfer to real frames? Each variant trains range 1 for
# 800 steps at batch 8 (seed 0, the CPU recipe with a 400-step rotation warm-up) from scratch, then
# benchmarks/image_reliance.py scores it alone with own / another scene's / blank images on: the
# cpu_varied test split, the cpu test split (the fixed KITTI rig), KITTI seq. 90 and the 6 KITTI object
# training frames (each with its own calibration), from fixed range-1 decalibrations.
# Run from the repository root:   bash benchmarks/ablate_transfer.sh [RUN_DIR] [VARIANT ...]
# Re-running resumes: train.py continues each workdir exactly, a finished score is skipped.
# KITTI data: $LCCNET_KITTI_DIR (default ../shared/kitti).
set -u
R=${1:-$HOME/lccnet_runs/transfer}; shift || true
KITTI=${LCCNET_KITTI_DIR:-../shared/kitti}
mkdir -p "$R"
BASE="--config.data.resample=antialias --config.loss.point_cloud_weight=0.0 --config.range.rotation_warmup_steps=400"
declare -A VARIANTS=(
  [fixed]="--config.data.builder_config=cpu"
  [rig]="--config.data.builder_config=cpu_randomized"
  [rig_match]="--config.data.builder_config=cpu_randomized --config.loss.match_weight=1.0"
  [varied]="--config.data.builder_config=cpu_varied"
  [varied_match]="--config.data.builder_config=cpu_varied --config.loss.match_weight=1.0"
  [varied_match_jit]="--config.data.builder_config=cpu_varied --config.loss.match_weight=1.0 --config.data.jitter=0.4"
  [varied_match_fs16]="--config.data.builder_config=cpu_varied --config.loss.match_weight=1.0 --config.model.feature_stride=16"
  [wide_match]="--config.data.builder_config=cpu_wide_rigs --config.loss.match_weight=1.0"
  [varied_match_grey]="--config.data.builder_config=cpu_varied --config.loss.match_weight=1.0 --config.data.resample=antialias_grey"
  [varied_match_edges]="--config.data.builder_config=cpu_varied --config.loss.match_weight=1.0 --config.data.resample=antialias_edges"
  [wide_match_edges]="--config.data.builder_config=cpu_wide_rigs --config.loss.match_weight=1.0 --config.data.resample=antialias_edges"
)
ORDER=(fixed rig rig_match varied_match varied_match_jit)
[ $# -gt 0 ] && ORDER=("$@")
score() {  # name out_subdir flags...
  local name=$1 out=$2; shift 2
  [ -f "$R/$name/$out/reliance.json" ] && return 0
  python benchmarks/image_reliance.py --checkpoints="$R/$name/train" --step=latest --ranges=1 "$@" \
    --out="$R/$name/$out" >> "$R/$name/score.log" 2>&1
}
for name in "${ORDER[@]}"; do
  [ -v "VARIANTS[$name]" ] || { echo "unknown variant $name (known: ${!VARIANTS[*]})" >&2; exit 2; }
  mkdir -p "$R/$name"
  echo "$(date -Is) start $name" >> "$R/ablate.log"
  # shellcheck disable=SC2086  # the variant's flags are words
  python train.py --config.workdir="$R/$name/train" --config.train.steps=800 --config.train.time_limit_min=240 \
    --config.train.progress_bar=False $BASE ${VARIANTS[$name]} >> "$R/$name/train.log" 2>&1 || exit 1
  score "$name" varied_test --builder_config=cpu_varied --split=test --seeds=0,1 || exit 1
  score "$name" cpu_test --builder_config=cpu --split=test --seeds=0,1 || exit 1
  score "$name" seq90 --kitti_root="$KITTI/odometry" --sequence=90 --seeds=0,1,2 || exit 1
  score "$name" object --kitti_root="$KITTI/object" --kitti_layout=object --sequence=training --image_shift=1 \
    --seeds=0,1,2 || exit 1
  echo "$(date -Is) done $name" >> "$R/ablate.log"
done
