#!/bin/sh
# Mixed run 8 (started 2026-12-15 in session 7; resumable):
# mixed 7's data and recipe (data-parallel over 2 local processes, 1 torch thread + 1 data worker
# each, batch 4 = 2 per rank, peak rate 1.5e-4), 4,000 steps (the rate decaying from step 2,000;
# planned as 7,000 and cut to 4,000 at step 300, still in the constant-rate phase, so that the whole
# schedule finishes inside session 7),
# from the session-7 shipped weights (commit 3222388), seed 12; Middlebury validation at the
# pipeline's size (commit aa8353d). Resumable: re-running resumes runs/mixed8/checkpoint.pt, or, on a machine without
# runs/mixed8, the state committed beside this script.
cd "$(dirname "$0")/../../.."
export OMP_WAIT_POLICY=PASSIVE
mkdir -p runs/mixed8
[ -f runs/mixed8/init.pt ] || git show 3222388:zipmvs_ros/weights/zipmvs.pt > runs/mixed8/init.pt
if [ ! -f runs/mixed8/checkpoint.pt ] && [ -f docs/training/mixed8/checkpoint.pt ]; then
  for f in checkpoint.pt best.pt best.json train_log.jsonl val_log.jsonl; do
    [ -f docs/training/mixed8/$f ] && cp docs/training/mixed8/$f runs/mixed8/$f
  done
fi
exec nice -n 5 .venv/bin/zipmvs-train --run-dir runs/mixed8 --init runs/mixed8/init.pt --processes 2 \
  --steps 4000 --lr 1.5e-4 --batch-size 4 --size 384x512 --crop 128x160 --scale-range 0.7 1.0 \
  --train-scenes 800 --val-scenes 12 --val-size 256x320 --cache-dir runs/mixed/cache \
  --middlebury ../shared/data/middlebury_eval3_q --sevenscenes ../shared/data/sevenscenes_seq --sevenscenes-val 8 \
  --mix synthetic=0.5,middlebury=0.25,sevenscenes=0.25 --bn-recalibrate 40 --validate-every 500 --checkpoint-every 50 \
  --workers 1 --threads 1 --seed 12 --no-progress --gds-choice-loss
