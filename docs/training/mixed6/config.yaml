# Mixed run 6 (started 2026-12-15 at the end of session 5 at step 0, stopped at 2,150, resumed and
# finished by session 6 at 18:22): data-parallel over 2 local processes (1 torch thread + 1 data
# worker each, batch 4 = 2 per rank), from the session-5 shipped weights (commit e01ca81, mixed 5's
# step 7,000), mixed 5's data and recipe, 7,000 steps (the learning rate decays from step 3,500),
# seed 10.
# Run from the repository root as: OMP_WAIT_POLICY=PASSIVE nice -n 5 zipmvs-train --config docs/training/mixed6/config.yaml
# Its final state (checkpoint with optimizer, best.pt) is in git history: docs/training/README.md.
run-dir: runs/mixed6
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
seed: 10
checkpoint-every: 50
init: runs/mixed6/init.pt
export: null
no-progress: true
verbose: false
init-weights:
  commit: e01ca81c5ad14d83447fd5aa2a0f00f78a15dfac
  path: zipmvs_ros/weights/zipmvs.pt
  sha256: 6ceeb46dc251cd07cb77486bb8734b01643cc89640b3b0ae0bc41a4b0367b644
