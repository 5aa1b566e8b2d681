# Session 13: ab800_fbn_nocap_head_band02_s22 training levels 2 and 1 and the refinement (--train-only
# regularizers.1,regularizers.2,ddr,gds,refine): --fine-inlier-band 0.02, no cap, rate 3e-5, EMA 0.995, 800 steps,
# --freeze-batchnorm, --validate-start, seed 22. Results: docs/precision.md. 2026-12-22 11:52-11:58 on the 2-core AMD EPYC VM,
# 1 thread, niced, two runs side by side. Run from the repository root as:
# OMP_WAIT_POLICY=PASSIVE nice -n 10 zipmvs-train --config docs/training/ab800_fbn_nocap_fine_band02_s22/config.yaml
# (init: the shipped weights of commit d461594, fetched by init-weights). Finished record: no checkpoint kept.
run-dir: runs/ab800_fbn_nocap_fine_band02_s22
steps: 800
batch-size: 2
lr: 3e-05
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
interval-cap-px: 0.0
bn-recalibrate: 0
train-only: regularizers.1,regularizers.2,ddr,gds,refine
freeze-batchnorm: true
gds-choice-loss: true
slot-loss: 0.0
loss-weights: ''
fine-inlier-band: 0.02
ema-decay: 0.995
export-best: null
cache-dir: runs/cache
device: cpu
threads: 1
processes: 1
workers: 0
seed: 22
checkpoint-every: 50
init: runs/init_d461594.pt
export: null
no-progress: true
verbose: false
init-weights:
  commit: d46159463f5face83696d43e5609576acfec0d75
  path: zipmvs_ros/weights/zipmvs.pt
  sha256: 3e65e0f1191cefa5d21be7fc202db126cdb181977383cfb437f0cc802debd679
