# Mixed run 7 (started 2026-12-15 at the end of session 6, finished in session 7): mixed 6's data
# and recipe (data-parallel over 2 local processes, 1 torch thread + 1 data worker each, batch 4 =
# 2 per rank), from the session-6 shipped weights (commit b3c5657), with half the peak learning
# rate (1.5e-4 instead of 3e-4: in mixed 5 and 6 the validation score fell 2-5 points during the
# 3e-4 phase before the decays recovered it), 7,000 steps (the rate decays from step 3,500),
# seed 11.
# Run from the repository root as: OMP_WAIT_POLICY=PASSIVE nice -n 5 zipmvs-train --config docs/training/mixed7/config.yaml
# Its final state (checkpoint with optimizer, best.pt) is in git history: docs/training/README.md.
run-dir: runs/mixed7
steps: 7000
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
seed: 11
checkpoint-every: 50
init: runs/mixed7/init.pt
export: null
no-progress: true
verbose: false
init-weights:
  commit: b3c56578854d9d1f5f2332d057c6ccd57e744f34
  path: zipmvs_ros/weights/zipmvs.pt
  sha256: 320b512e2fe429f73e1a700df36ddff45841b4e8080ac2f4306c042f3ce7ec5e
