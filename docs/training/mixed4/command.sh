#!/bin/sh
# Mixed run 4 (started 2026-12-15 at the end of session 3, meant to be resumed by later sessions):
# data-parallel over 2 local processes (1 torch thread + 1 data worker each, batch 4 = 2 per rank),
# from the session-3 shipped weights (commit 1710f7d), 7-Scenes with its colour intrinsics.
# Resumable: re-running resumes runs/mixed4/checkpoint.pt. Session 3 stopped it at step 750
# (validation at step 500: score 0.410, below the 0.431 the shipped soup scored in the session-3
# scan on the same validation sets, so best.pt here is not shipped).
# Session 4 resumed it at step 1000 and, at step 3000 (before the schedule's first decay), cut it
# from 10,000 to 8,000 steps so its learning-rate schedule completes within that session; it
# finished there (13:24). Best validation: step 7,500, score 0.460. The session-4 shipped weights
# are the soup of its steps 7,000 / 7,300 / 7,500 / 7,800 / 8,000 (docs/training/soup4_interpolation.json).
cd "$(dirname "$0")/../../.."
export OMP_WAIT_POLICY=PASSIVE
mkdir -p runs/mixed4
[ -f runs/mixed4/init.pt ] || git show 1710f7d:zipmvs_ros/weights/zipmvs.pt > runs/mixed4/init.pt
# A fresh machine has no runs/: resume from the state committed beside this script (step 750 of
# session 3: checkpoint with optimizer, best weights, logs). A local, newer run folder wins.
if [ ! -f runs/mixed4/checkpoint.pt ]; then
  for f in checkpoint.pt best.pt best.json train_log.jsonl val_log.jsonl; do
    cp docs/training/mixed4/$f runs/mixed4/$f
  done
fi
exec nice -n 5 .venv/bin/zipmvs-train --run-dir runs/mixed4 --init runs/mixed4/init.pt --processes 2 \
  --steps 8000 --lr 3e-4 --batch-size 4 --size 384x512 --crop 128x160 --scale-range 0.7 1.0 \
  --train-scenes 800 --val-scenes 12 --val-size 256x320 --cache-dir runs/mixed/cache \
  --middlebury ../shared/data/middlebury_eval3_q --sevenscenes ../shared/data/sevenscenes_seq --sevenscenes-val 8 \
  --mix synthetic=0.5,middlebury=0.25,sevenscenes=0.25 --bn-recalibrate 40 --validate-every 500 --checkpoint-every 50 \
  --workers 1 --threads 1 --seed 8 --no-progress --gds-choice-loss
