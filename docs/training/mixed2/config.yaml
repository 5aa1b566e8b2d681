# Phase 2 of the mixed-data run (session 2, 2026-12-15, finished): from phase 1's best (step 1700),
# more synthetic share, lower lr. init runs/mixed/best.pt is mixed 1's best.pt (step 1,700), which
# was never committed, so no init-weights hash is recorded.
# Run from the repository root as: OMP_WAIT_POLICY=PASSIVE nice -n 5 zipmvs-train --config docs/training/mixed2/config.yaml
# Its checkpoints were never committed (config, logs and best.json are the record).
run-dir: runs/mixed2
steps: 900
batch-size: 4
lr: 0.0002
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
validate-every: 300
no-gds: false
ddr-spacing: adaptive
bn-recalibrate: 40
gds-choice-loss: true
export-best: null
cache-dir: runs/mixed/cache
device: cpu
threads: 1
processes: 1
workers: 1
seed: 4
checkpoint-every: 50
init: runs/mixed/best.pt
export: null
no-progress: true
verbose: false
