# Mixed run 8 (session 7, 2026-12-15, 20:51-22:07, finished): mixed 7's data and recipe
# (data-parallel over 2 local processes, 1 torch thread + 1 data worker each, batch 4 = 2 per
# rank, peak rate 1.5e-4), 4,000 steps (the rate decaying from step 2,000; planned as 7,000 and
# cut to 4,000 at step 300, still in the constant-rate phase, so that the whole schedule finishes
# inside session 7), from the session-7 shipped weights (commit 3222388), seed 12; Middlebury
# validation at the pipeline's size (commit aa8353d).
# Run from the repository root as: OMP_WAIT_POLICY=PASSIVE nice -n 5 zipmvs-train --config docs/training/mixed8/config.yaml
# Its final state (checkpoint with optimizer, best.pt) is in git history: docs/training/README.md.
run-dir: runs/mixed8
steps: 4000
batch-size: 4
lr: 0.00015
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
seed: 12
checkpoint-every: 50
init: runs/mixed8/init.pt
export: null
no-progress: true
verbose: false
init-weights:
  commit: 32223883b8dd94b44181a9a2b00a87eccc9b978e
  path: zipmvs_ros/weights/zipmvs.pt
  sha256: 30a9706f92c45f0631c64612ce6f66f1a7c7c26fd091a0a0a78e3a6b3df77348
