#!/bin/sh
# Mixed run 7 (started 2026-12-15 at the end of session 6, meant to be resumed by later sessions):
# mixed 6's data and recipe (data-parallel over 2 local processes, 1 torch thread + 1 data worker
# each, batch 4 = 2 per rank), from the session-6 shipped weights (commit b3c5657), with half the peak learning
# rate (1.5e-4 instead of 3e-4: in mixed 5 and 6 the validation score fell 2-5 points during the
# 3e-4 phase before the decays recovered it), 7,000 steps (the rate decays from step 3,500),
# seed 11. Resumable: re-running resumes runs/mixed7/checkpoint.pt, or, on a machine without
# runs/mixed7, the state committed beside this script.
cd "$(dirname "$0")/../../.."
export OMP_WAIT_POLICY=PASSIVE
mkdir -p runs/mixed7
[ -f runs/mixed7/init.pt ] || git show b3c5657:zipmvs_ros/weights/zipmvs.pt > runs/mixed7/init.pt
if [ ! -f runs/mixed7/checkpoint.pt ] && [ -f docs/training/mixed7/checkpoint.pt ]; then
  for f in checkpoint.pt best.pt best.json train_log.jsonl val_log.jsonl; do
    [ -f docs/training/mixed7/$f ] && cp docs/training/mixed7/$f runs/mixed7/$f
  done
fi
exec nice -n 5 .venv/bin/zipmvs-train --run-dir runs/mixed7 --init runs/mixed7/init.pt --processes 2 \
  --steps 7000 --lr 1.5e-4 --batch-size 4 --size 384x512 --crop 128x160 --scale-range 0.7 1.0 \
  --train-scenes 800 --val-scenes 12 --val-size 256x320 --cache-dir runs/mixed/cache \
  --middlebury ../shared/data/middlebury_eval3_q --sevenscenes ../shared/data/sevenscenes_seq --sevenscenes-val 8 \
  --mix synthetic=0.5,middlebury=0.25,sevenscenes=0.25 --bn-recalibrate 40 --validate-every 500 --checkpoint-every 50 \
  --workers 1 --threads 1 --seed 11 --no-progress --gds-choice-loss
