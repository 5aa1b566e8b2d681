# Mixed run 4 (sessions 3-4, 2026-12-15, finished): data-parallel over 2 local processes (1 torch
# thread + 1 data worker each, batch 4 = 2 per rank), from the session-3 shipped weights (commit
# 1710f7d), 7-Scenes with its colour intrinsics. Session 3 stopped it at step 750 (validation at
# step 500: score 0.410, below the 0.431 the shipped soup scored in the session-3 scan on the same
# validation sets). Session 4 resumed it at step 1000 and, at step 3000 (before the schedule's
# first decay), cut it from 10,000 to 8,000 steps so its learning-rate schedule completes within
# that session; it finished there (13:24). Best validation: step 7,500, score 0.460. The session-4
# shipped weights are the soup of its steps 7,000 / 7,300 / 7,500 / 7,800 / 8,000
# (docs/training/soup4_interpolation.json).
# Run from the repository root as: OMP_WAIT_POLICY=PASSIVE nice -n 5 zipmvs-train --config docs/training/mixed4/config.yaml
# Its final state (checkpoint with optimizer, best.pt) is in git history: docs/training/README.md.
run-dir: runs/mixed4
steps: 8000
batch-size: 4
lr: 0.0003
size: 384x512
views: 5
family: mixed
train-scenes: 800
train-start: 0
val-scenes: 12
mvsnet: []
no-synthetic: false
middlebury: ../shared/data/middlebury_eval3_q
middlebury-val: Adirondack,Pipes,Vintage
sevenscenes: ../shared/data/sevenscenes_seq
sevenscenes-val: 8
crop: 128x160
scale-range:
- 0.7
- 1.0
no-augment: false
mix: synthetic=0.5,middlebury=0.25,sevenscenes=0.25
val-size: 256x320
validate-every: 500
no-gds: false
ddr-spacing: adaptive
bn-recalibrate: 40
gds-choice-loss: true
export-best: null
cache-dir: runs/mixed/cache
device: cpu
threads: 1
processes: 2
workers: 1
seed: 8
checkpoint-every: 50
init: runs/mixed4/init.pt
export: null
no-progress: true
verbose: false
init-weights:
  commit: 1710f7df72fe9451b1e0fb67b36d5c81025f5f1f
  path: zipmvs_ros/weights/zipmvs.pt
  sha256: caa0dd7d5ddfdc293c4c38bc41125f33813b0997314a0e8c71ce7ccb61a70aeb
