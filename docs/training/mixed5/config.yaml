# Mixed run 5 (started 2026-12-15 at the end of session 4, resumed and finished by session 5 at
# 16:03): data-parallel over 2 local processes (1 torch thread + 1 data worker each, batch 4 = 2
# per rank), from the session-4 shipped weights (commit db251cd), same data and recipe as mixed 4,
# 8,000 steps, cut to 7,000 at step 1,100 at the start of session 5 so the whole decay schedule
# fits in one session (the learning rate decays from step 3,500).
# Run from the repository root as: OMP_WAIT_POLICY=PASSIVE nice -n 5 zipmvs-train --config docs/training/mixed5/config.yaml
# Its final state (checkpoint with optimizer, best.pt) is in git history: docs/training/README.md.
run-dir: runs/mixed5
steps: 7000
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
seed: 9
checkpoint-every: 50
init: runs/mixed5/init.pt
export: null
no-progress: true
verbose: false
init-weights:
  commit: db251cd1ab175c8bdfbd3dc74d2b9bd83e1eaee9
  path: zipmvs_ros/weights/zipmvs.pt
  sha256: 2a04c951c33c00ebe94d62b7343dac1c9773dbceeb14320e8da2d0026df1b50e
