# Crop run (session 10, 2026-12-18, 16:56-18:26 UTC, finished): the shipped weights (commit 3830fd1,
# d461594's file) fine-tuned on 256x320 windows (level 3 32x40), batch 4 data-parallel over 2 local
# processes (1 torch thread + 1 data worker each), 7-Scenes and Middlebury as in crop192, 196 cached
# synthetic training scenes, rate 5e-5 (divided by 1.5 at steps 600, 700, ..., 1,100), 1,200 steps, seed 31, beside
# the session's node benchmarks on the 2-core Xeon VM (~4 s per step). Snapshots every 100 steps went
# to runs/ (not kept) for the soup of steps 800-1,200 (docs/training/soup_crop256_interpolation.json).
# Run from the repository root as: OMP_WAIT_POLICY=PASSIVE nice -n 19 zipmvs-train --config docs/training/crop256/config.yaml
run-dir: runs/crop256
steps: 1200
batch-size: 4
lr: 5e-05
size: 384x512
views: 5
family: mixed
train-scenes: 196
train-start: 0
val-scenes: 12
mvsnet: []
no-synthetic: false
middlebury: ../shared/data/middlebury_eval3_q
middlebury-val: Adirondack,Pipes,Vintage
sevenscenes: ../shared/data/sevenscenes_seq
sevenscenes-val: 8
crop: 256x320
scale-range:
- 0.7
- 1.0
no-augment: false
mix: synthetic=0.5,middlebury=0.25,sevenscenes=0.25
val-size: 256x320
validate-every: 400
no-gds: false
ddr-spacing: adaptive
hypothesis-offsets: false
bn-recalibrate: 40
gds-choice-loss: true
export-best: null
cache-dir: runs/cache
device: cpu
threads: 1
processes: 2
workers: 1
seed: 31
checkpoint-every: 50
init: runs/crop256/init.pt
export: null
no-progress: true
verbose: false
init-weights:
  commit: 3830fd142c934115395855a2e0ec8ed1b7d6ecb8
  path: zipmvs_ros/weights/zipmvs.pt
  sha256: 3e65e0f1191cefa5d21be7fc202db126cdb181977383cfb437f0cc802debd679
