#!/bin/sh
# Phase 2 of the mixed-data run: from phase 1's best (step 1700), more synthetic share, lower lr.
# runs/mixed/best.pt is mixed 1's best (step 1700; docs/training/mixed1/command.sh).
cd "$(dirname "$0")/../../.."
export OMP_WAIT_POLICY=PASSIVE
exec nice -n 5 .venv/bin/zipmvs-train --run-dir runs/mixed2 --init runs/mixed/best.pt \
  --steps 900 --lr 2e-4 --batch-size 4 --size 384x512 --crop 128x160 --scale-range 0.7 1.0 \
  --train-scenes 800 --val-scenes 12 --val-size 256x320 --cache-dir runs/mixed/cache \
  --middlebury ../shared/data/middlebury_eval3_q --sevenscenes ../shared/data/sevenscenes_seq --sevenscenes-val 8 \
  --mix synthetic=0.5,middlebury=0.25,sevenscenes=0.25 --bn-recalibrate 40 --validate-every 300 --checkpoint-every 50 \
  --workers 1 --threads 1 --seed 4 --no-progress --gds-choice-loss
