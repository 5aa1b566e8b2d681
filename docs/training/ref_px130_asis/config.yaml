# Session 13: the reference row for the px130 A/Bs: d461594's weights with --interval-cap-px 130 validated as the file is
# (--validate-start: the step-0 record; --freeze-batchnorm, no re-estimation; one step at rate 1e-12 after it).
# 2026-12-22 09:56-09:58 on the 2-core AMD EPYC VM, 1 thread. Run from the repository root as:
# zipmvs-train --config docs/training/ref_px130_asis/config.yaml
run-dir: runs/ref_px130_asis
steps: 1
batch-size: 2
lr: 1e-12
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
validate-start: true
no-gds: false
ddr-spacing: adaptive
hypothesis-offsets: false
interval-cap: null
interval-cap-px: 130.0
bn-recalibrate: 0
freeze-batchnorm: true
gds-choice-loss: true
slot-loss: 0.0
loss-weights: ''
ema-decay: 0.995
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
