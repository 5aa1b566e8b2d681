# Memorisation test (session 9, 2026-12-18, 15:08-16:11, finished): the shipped weights trained on Middlebury ArtL alone,
# whole image, no augmentation, batch 1, 1e-4, 400 steps (docs/precision.md).
# Run from the repository root as: OMP_WAIT_POLICY=PASSIVE nice -n 15 zipmvs-train --config docs/training/mem_control/config.yaml
# after linking runs/mem_artl/ArtL and runs/mem_artl/ArtLVal to ../shared/data/middlebury_eval3_q/ArtL (the scene
# is both the training and the validation set); init: the shipped weights of d461594. Finished: no checkpoint kept.
run-dir: runs/mem_control
steps: 400
batch-size: 1
lr: 0.0001
size: 128x160
views: 5
family: mixed
train-scenes: 1500
train-start: 0
val-scenes: 0
mvsnet: []
no-synthetic: true
middlebury: runs/mem_artl
middlebury-val: ArtLVal
sevenscenes: null
sevenscenes-val: 8
crop: null
scale-range:
- 1.0
- 1.0
no-augment: true
mix: ''
val-size: null
validate-every: 25
no-gds: false
ddr-spacing: adaptive
hypothesis-offsets: false
bn-recalibrate: 0
gds-choice-loss: false
export-best: null
cache-dir: null
device: cpu
threads: 1
processes: 1
workers: 0
seed: 0
checkpoint-every: 50
init: runs/init_d461594.pt
export: null
no-progress: true
verbose: false
init-weights:
  commit: d46159463f5face83696d43e5609576acfec0d75
  path: zipmvs_ros/weights/zipmvs.pt
  sha256: 3e65e0f1191cefa5d21be7fc202db126cdb181977383cfb437f0cc802debd679
