#!/bin/sh
# Mixed run 5 (started 2026-12-15 at the end of session 4, resumed and finished by session 5 at 16:03):
# data-parallel over 2 local processes (1 torch thread + 1 data worker each, batch 4 = 2 per rank),
# from the session-4 shipped weights (commit db251cd), same data and recipe as mixed 4, 8,000 steps (cut to 7,000 at step 1,100 at the start of session 5 so the whole decay schedule fits in one session)
# (the learning rate decays from step 3,500). Resumable: re-running resumes runs/mixed5/checkpoint.pt,
# or, on a machine without runs/mixed5, the state committed beside this script.
cd "$(dirname "$0")/../../.."
export OMP_WAIT_POLICY=PASSIVE
mkdir -p runs/mixed5
[ -f runs/mixed5/init.pt ] || git show db251cd:zipmvs_ros/weights/zipmvs.pt > runs/mixed5/init.pt
if [ ! -f runs/mixed5/checkpoint.pt ] && [ -f docs/training/mixed5/checkpoint.pt ]; then
  for f in checkpoint.pt best.pt best.json train_log.jsonl val_log.jsonl; do
    [ -f docs/training/mixed5/$f ] && cp docs/training/mixed5/$f runs/mixed5/$f
  done
fi
exec nice -n 5 .venv/bin/zipmvs-train --run-dir runs/mixed5 --init runs/mixed5/init.pt --processes 2 \
  --steps 7000 --lr 3e-4 --batch-size 4 --size 384x512 --crop 128x160 --scale-range 0.7 1.0 \
  --train-scenes 800 --val-scenes 12 --val-size 256x320 --cache-dir runs/mixed/cache \
  --middlebury ../shared/data/middlebury_eval3_q --sevenscenes ../shared/data/sevenscenes_seq --sevenscenes-val 8 \
  --mix synthetic=0.5,middlebury=0.25,sevenscenes=0.25 --bn-recalibrate 40 --validate-every 500 --checkpoint-every 50 \
  --workers 1 --threads 1 --seed 9 --no-progress --gds-choice-loss
