#!/bin/sh
# Mixed run 3b (2026-12-15, session 3; beside run 3 on the second core, more real share, for a weight soup): from the shipped weights of session 2 (commit 98e592e,
# zipmvs_ros/weights/zipmvs.pt), with 7-Scenes read through its colour camera's intrinsics and
# depth registered onto the colour grid (data/sevenscenes.py; sessions 1-2 trained on 7-Scenes with
# the depth camera's K for the colour images). Resumable: re-running resumes runs/mixed3b/checkpoint.pt.
# runs/mixed/cache holds the 800 synthetic 384x512 training scenes (rendered on first use).
cd "$(dirname "$0")/../../.."
export OMP_WAIT_POLICY=PASSIVE
mkdir -p runs/mixed3b
[ -f runs/mixed3b/init.pt ] || git show 98e592e:zipmvs_ros/weights/zipmvs.pt > runs/mixed3b/init.pt
exec nice -n 5 .venv/bin/zipmvs-train --run-dir runs/mixed3b --init runs/mixed3b/init.pt \
  --steps 5000 --lr 3e-4 --batch-size 4 --size 384x512 --crop 128x160 --scale-range 0.7 1.0 \
  --train-scenes 800 --val-scenes 12 --val-size 256x320 --cache-dir runs/mixed/cache \
  --middlebury ../shared/data/middlebury_eval3_q --sevenscenes ../shared/data/sevenscenes_seq --sevenscenes-val 8 \
  --mix synthetic=0.4,middlebury=0.3,sevenscenes=0.3 --bn-recalibrate 40 --validate-every 500 --checkpoint-every 50 \
  --workers 1 --threads 1 --seed 6 --no-progress --gds-choice-loss
