#!/bin/sh
# Crop run (session 8, 2026-12-18; resumable): the session-7 weights (commit 3222388) fine-tuned
# on 192x256 windows instead of 128x160 (level 3 24x32 instead of 16x20, so its 3D U-Net's
# deepest stage is 3x4 instead of 2x3 cells: less of it is border), half mixed 8's rate
# (7.5e-5, decaying from step 1,200), 2,400 steps, data-parallel over 2 local processes (1 torch
# thread + 1 data worker each, batch 4 = 2 per rank), 400 synthetic training scenes (their cache
# was gone; 800 would take ~12 min to render), seed 13, the same mix, validation and GDS loss
# as mixed 7/8. Re-running resumes runs/crop192/checkpoint.pt, or, on a machine without
# runs/crop192, the state committed beside this script.
cd "$(dirname "$0")/../../.."
export OMP_WAIT_POLICY=PASSIVE
mkdir -p runs/crop192
[ -f runs/crop192/init.pt ] || git show 3222388:zipmvs_ros/weights/zipmvs.pt > runs/crop192/init.pt
if [ ! -f runs/crop192/checkpoint.pt ] && [ -f docs/training/crop192/checkpoint.pt ]; then
  for f in checkpoint.pt best.pt best.json train_log.jsonl val_log.jsonl; do
    [ -f docs/training/crop192/$f ] && cp docs/training/crop192/$f runs/crop192/$f
  done
fi
exec nice -n 5 .venv/bin/zipmvs-train --run-dir runs/crop192 --init runs/crop192/init.pt --processes 2 \
  --steps 2400 --lr 7.5e-5 --batch-size 4 --size 384x512 --crop 192x256 --scale-range 0.7 1.0 \
  --train-scenes 400 --val-scenes 12 --val-size 256x320 --cache-dir runs/mixed/cache \
  --middlebury ../shared/data/middlebury_eval3_q --sevenscenes ../shared/data/sevenscenes_seq --sevenscenes-val 8 \
  --mix synthetic=0.5,middlebury=0.25,sevenscenes=0.25 --bn-recalibrate 40 --validate-every 400 --checkpoint-every 50 \
  --workers 1 --threads 1 --seed 13 --no-progress --gds-choice-loss
