#!/bin/sh
# Mixed run 3 (2026-12-15, session 3): from the shipped weights of session 2 (commit 98e592e,
# zipmvs_ros/weights/zipmvs.pt), with 7-Scenes read through its colour camera's intrinsics and
# depth registered onto the colour grid (data/sevenscenes.py; sessions 1-2 trained on 7-Scenes with
# the depth camera's K for the colour images). Resumable: re-running resumes runs/mixed3/checkpoint.pt.
# runs/mixed/cache holds the 800 synthetic 384x512 training scenes (rendered on first use).
# As run: --steps was 8000 until step 200 and 5600 until step 300 (before any decay, so the schedule
# equals a plain 5000-step run); steps 150-200 ran with --threads 2 (no faster than 1).
cd "$(dirname "$0")/../../.."
export OMP_WAIT_POLICY=PASSIVE
mkdir -p runs/mixed3
[ -f runs/mixed3/init.pt ] || git show 98e592e:zipmvs_ros/weights/zipmvs.pt > runs/mixed3/init.pt
exec nice -n 5 .venv/bin/zipmvs-train --run-dir runs/mixed3 --init runs/mixed3/init.pt \
  --steps 5000 --lr 3e-4 --batch-size 4 --size 384x512 --crop 128x160 --scale-range 0.7 1.0 \
  --train-scenes 800 --val-scenes 12 --val-size 256x320 --cache-dir runs/mixed/cache \
  --middlebury ../shared/data/middlebury_eval3_q --sevenscenes ../shared/data/sevenscenes_seq --sevenscenes-val 8 \
  --mix synthetic=0.5,middlebury=0.25,sevenscenes=0.25 --bn-recalibrate 40 --validate-every 500 --checkpoint-every 50 \
  --workers 1 --threads 1 --seed 5 --no-progress --gds-choice-loss
