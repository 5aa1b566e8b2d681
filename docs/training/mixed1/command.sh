#!/bin/sh
# Mixed phase 1 as it ran (2026-12-15), resumable: re-running resumes from runs/mixed/checkpoint.pt.
# Steps 0-150 ran without --gds-choice-loss; steps 0-1400 with --mix synthetic=0.3,middlebury=0.35,sevenscenes=0.35
# and without --bn-recalibrate; --steps was 5000 until step 550 and 2000 until step 750 (before any decay).
cd "$(dirname "$0")/../../.."
export OMP_WAIT_POLICY=PASSIVE
mkdir -p runs/mixed
git show 2f392e6:zipmvs_ros/weights/zipmvs_synthetic.pt > runs/mixed/phase3_synthetic.pt
exec nice -n 5 zipmvs-train --run-dir runs/mixed --init runs/mixed/phase3_synthetic.pt \
  --steps 1700 --lr 5e-4 --batch-size 4 --size 384x512 --crop 128x160 --scale-range 0.7 1.0 \
  --train-scenes 800 --val-scenes 12 --val-size 256x320 \
  --middlebury ../shared/data/middlebury_eval3_q --sevenscenes ../shared/data/sevenscenes_seq --sevenscenes-val 8 \
  --mix synthetic=0.5,middlebury=0.25,sevenscenes=0.25 --bn-recalibrate 40 --validate-every 250 --checkpoint-every 50 \
  --workers 1 --threads 1 --seed 3 --no-progress --gds-choice-loss
