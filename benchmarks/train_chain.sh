#!/usr/bin/env bash
# The CPU recipe end to end: the five range models on synthetic scenes (configs/synthetic.py:1..5, each
# step-defined; range k > 1 fine-tunes range k-1), then eval.py on the cpu test split from fixed
# +-1.5 m / +-20 deg decalibrations, network alone and with the edge alignment (--refine).
# Run from the repository root:   bash benchmarks/train_chain.sh [RUN_DIR [BUILDER_CONFIG]]
# BUILDER_CONFIG (default: the configs' own) is the lccnet_synthetic config trained and evaluated on.
# Re-running resumes: train.py continues each workdir exactly, a finished stage or evaluation is skipped.
set -u
R=${1:-runs/chain}
DATA=${2:-}
DATA_FLAG=""
[ -n "$DATA" ] && DATA_FLAG="--config.data.builder_config=$DATA"
mkdir -p "$R"
for k in 1 2 3 4 5; do
  init=""
  [ "$k" -gt 1 ] && init="--config.init_from=$R/synthetic_range_$((k - 1))"
  echo "$(date -Is) start range $k" >> "$R/chain.log"
  # shellcheck disable=SC2086
  python train.py --config "configs/synthetic.py:$k" --config.workdir="$R/synthetic_range_$k" $init \
    $DATA_FLAG --config.train.progress_bar=False >> "$R/train_range_$k.log" 2>&1 || exit 1
  echo "$(date -Is) done range $k" >> "$R/chain.log"
done
CSV=$R/test_decalibrations_1.5m_20deg.csv
[ -f "$CSV" ] && DECAL="--decalibration_csv=$CSV" || DECAL=""
if [ ! -f "$R/eval_chain/summary.json" ]; then
  # shellcheck disable=SC2086
  python eval.py --checkpoints="$R"/synthetic_range_{1,2,3,4,5} \
    --builder_config="${DATA:-cpu}" --split=test $DECAL --multi_frame_trials=5 --multi_frame_frames=50 --refine \
    --out_dir="$R/eval_chain" >> "$R/eval_chain.log" 2>&1 || exit 1
fi
echo "$(date -Is) evaluated" >> "$R/chain.log"
