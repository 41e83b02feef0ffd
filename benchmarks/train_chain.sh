#!/usr/bin/env bash
# The five range models end to end, each step-defined (range k > 1 fine-tunes range k-1), then eval.py from fixed
# +-1.5 m / +-20 deg decalibrations, network alone and with the edge alignment (--refine).
# Run from the repository root:
#   bash benchmarks/train_chain.sh [RUN_DIR [DATA]] [--config.FIELD=VALUE ...]
# DATA is a config file (configs/kitti_raw.py: the real KITTI raw drives laid out in ~/kitti_raw) or a lccnet_synthetic
# builder config (default: configs/synthetic.py with its own builder config). Flags after it go to every stage.
#   synthetic: evaluated on the builder config's test split (50-frame multi-frame trials).
#   kitti_raw: evaluated on KITTI seq. 90 (11 frames of the training day, not in the drives), on the held-out drive
#              and on object training/000000 (another day), 10-frame multi-frame trials where the frames allow.
# Re-running resumes: train.py continues each workdir exactly, a finished stage or evaluation is skipped.
set -u
R=${1:-runs/chain}; shift || true
DATA=${1:-}; shift || true
CONFIG=configs/synthetic.py
DATA_FLAG=()
case "$DATA" in
  "") ;;
  *.py) CONFIG=$DATA ;;
  *) DATA_FLAG=("--config.data.builder_config=$DATA") ;;
esac
NAME=$(basename "$CONFIG" .py)
KITTI=${LCCNET_KITTI_DIR:-../shared/kitti}
mkdir -p "$R"
for k in 1 2 3 4 5; do
  init=()
  [ "$k" -gt 1 ] && init=("--config.init_from=$R/${NAME}_range_$((k - 1))")
  echo "$(date -Is) start range $k" >> "$R/chain.log"
  python train.py --config "$CONFIG:$k" --config.workdir="$R/${NAME}_range_$k" "${init[@]}" \
    "${DATA_FLAG[@]}" --config.train.progress_bar=False "$@" >> "$R/train_range_$k.log" 2>&1 || exit 1
  echo "$(date -Is) done range $k" >> "$R/chain.log"
done
STAGES=()
for k in 1 2 3 4 5; do STAGES+=("--checkpoints=$R/${NAME}_range_$k"); done
evaluate() {  # out-name eval.py flags...
  local out=$R/$1; shift
  [ -f "$out/summary.json" ] && return 0
  python eval.py "${STAGES[@]}" --refine --out_dir="$out" "$@" >> "$out.log" 2>&1
}
if [ "$NAME" = kitti_raw ]; then
  evaluate eval_seq90 --kitti_root="$KITTI/odometry" --sequence=90 --multi_frame_trials=10 --multi_frame_frames=10 \
    --decalibration_csv="$R/seq90_decalibrations_1.5m_20deg.csv" || exit 1
  evaluate eval_drive --dataset=kitti_raw --builder_config=2011_09_26 --split=validation --multi_frame_trials=10 \
    --multi_frame_frames=10 --decalibration_csv="$R/drive_decalibrations_1.5m_20deg.csv" || exit 1
  evaluate eval_rotated --kitti_root="$KITTI/odometry" --sequence=90 --rig_rotation_deg=5 --multi_frame_trials=10 \
    --multi_frame_frames=10 --decalibration_csv="$R/seq90_decalibrations_1.5m_20deg.csv" || exit 1
  evaluate eval_otherday --kitti_root="$KITTI/object" --kitti_layout=object --sequence=training --num_frames=1 \
    --multi_frame_trials=0 --decalibration_csv="$R/otherday_decalibrations_1.5m_20deg.csv" || exit 1
else
  CSV=$R/test_decalibrations_1.5m_20deg.csv
  DECAL=()
  [ -f "$CSV" ] && DECAL=("--decalibration_csv=$CSV")
  evaluate eval_chain --builder_config="${DATA:-cpu}" --split=test "${DECAL[@]}" --multi_frame_trials=5 \
    --multi_frame_frames=50 || exit 1
fi
echo "$(date -Is) evaluated" >> "$R/chain.log"
