# Crop run (session 8, 2026-12-18, 06:11-07:33, finished): the session-7 weights (commit 3222388)
# fine-tuned on 192x256 windows instead of 128x160 (level 3 24x32 instead of 16x20, so its 3D
# U-Net's deepest stage is 3x4 instead of 2x3 cells: less of it is border), half mixed 8's rate
# (7.5e-5, decaying from step 1,200), 2,400 steps, data-parallel over 2 local processes (1 torch
# thread + 1 data worker each, batch 4 = 2 per rank), 400 synthetic training scenes (their cache
# was gone; 800 would take ~12 min to render), seed 13, the same mix, validation and GDS loss
# as mixed 7/8.
# Run from the repository root as: OMP_WAIT_POLICY=PASSIVE nice -n 5 zipmvs-train --config docs/training/crop192/config.yaml
# Its final state (checkpoint with optimizer, best.pt) is in git history: docs/training/README.md.
run-dir: runs/crop192
steps: 2400
batch-size: 4
lr: 7.5e-05
size: 384x512
views: 5
family: mixed
train-scenes: 400
train-start: 0
val-scenes: 12
mvsnet: []
no-synthetic: false
middlebury: ../shared/data/middlebury_eval3_q
middlebury-val: Adirondack,Pipes,Vintage
sevenscenes: ../shared/data/sevenscenes_seq
sevenscenes-val: 8
crop: 192x256
scale-range:
- 0.7
- 1.0
no-augment: false
mix: synthetic=0.5,middlebury=0.25,sevenscenes=0.25
val-size: 256x320
validate-every: 400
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
seed: 13
checkpoint-every: 50
init: runs/crop192/init.pt
export: null
no-progress: true
verbose: false
init-weights:
  commit: 32223883b8dd94b44181a9a2b00a87eccc9b978e
  path: zipmvs_ros/weights/zipmvs.pt
  sha256: 30a9706f92c45f0631c64612ce6f66f1a7c7c26fd091a0a0a78e3a6b3df77348
