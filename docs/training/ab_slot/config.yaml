# A/B pilot of --slot-loss 0.05 (session 10, 2026-12-18, 18:59-19:25, stopped at step ~860 of 1,200 once
# step 800 had been validated): ab_control's config (session 9: the shipped weights, seed 21, 128x160
# windows, batch 2, 1.5e-4, the same data order) with the slot cross-entropy at levels 2 and 1, 2 torch
# threads on the 2-core Xeon VM. Validation at 400 / 800 against ab_control's: docs/precision.md.
# Run from the repository root as: OMP_WAIT_POLICY=PASSIVE nice -n 10 zipmvs-train --config docs/training/ab_slot/config.yaml
run-dir: runs/ab_slot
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
slot-loss: 0.05
export-best: null
cache-dir: runs/cache
device: cpu
threads: 2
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
