# A/B control (session 9, 2026-12-18, 14:35-15:55, stopped at step ~1,060 of 1,200 after the step-800 decision):
# the shipped weights fine-tuned with the paper's cost-only regulariser input; paired with ab_offsets
# (same seed 21, data order, rate, windows; the two ran side by side, 1 thread each, on a loaded 2-core Xeon).
# Run from the repository root as: OMP_WAIT_POLICY=PASSIVE nice -n 8 zipmvs-train --config docs/training/ab_control/config.yaml
# (init: the shipped weights of commit d461594, fetched by init-weights). Finished record: no checkpoint kept.
run-dir: runs/ab_control
steps: 1200
batch-size: 2
lr: 0.00015
size: 384x512
views: 5
family: mixed
train-scenes: 200
train-start: 0
val-scenes: 8
mvsnet: []
no-synthetic: false
middlebury: ../shared/data/middlebury_eval3_q
middlebury-val: Adirondack,Pipes,Vintage
sevenscenes: ../shared/data/sevenscenes_seq
sevenscenes-val: 4
crop: 128x160
scale-range:
- 0.7
- 1.0
no-augment: false
mix: synthetic=0.34,middlebury=0.33,sevenscenes=0.33
val-size: 256x320
validate-every: 400
no-gds: false
ddr-spacing: adaptive
hypothesis-offsets: false
bn-recalibrate: 20
gds-choice-loss: true
export-best: null
cache-dir: runs/cache
device: cpu
threads: 1
processes: 1
workers: 0
seed: 21
checkpoint-every: 50
init: runs/init_d461594.pt
export: null
no-progress: true
verbose: false
init-weights:
  commit: d46159463f5face83696d43e5609576acfec0d75
  path: zipmvs_ros/weights/zipmvs.pt
  sha256: 3e65e0f1191cefa5d21be7fc202db126cdb181977383cfb437f0cc802debd679
