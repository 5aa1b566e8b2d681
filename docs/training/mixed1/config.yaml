# Mixed phase 1 (session 2, 2026-12-15, finished), from the synthetic-only weights.
# As run: steps 0-150 without gds-choice-loss; steps 0-1400 with mix
# synthetic=0.3,middlebury=0.35,sevenscenes=0.35 and without bn-recalibrate; steps was 5000 until
# step 550 and 2000 until step 750 (before any decay).
# Run from the repository root as: OMP_WAIT_POLICY=PASSIVE nice -n 5 zipmvs-train --config docs/training/mixed1/config.yaml
# Its checkpoints were never committed (config, logs and best.json are the record).
run-dir: runs/mixed
steps: 1700
batch-size: 4
lr: 0.0005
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
validate-every: 250
no-gds: false
ddr-spacing: adaptive
bn-recalibrate: 40
gds-choice-loss: true
export-best: null
cache-dir: null
device: cpu
threads: 1
processes: 1
workers: 1
seed: 3
checkpoint-every: 50
init: runs/mixed/phase3_synthetic.pt
export: null
no-progress: true
verbose: false
init-weights:
  commit: 2f392e62806a7d5fb07e68e1dedc669ce7f6597f
  path: zipmvs_ros/weights/zipmvs_synthetic.pt
  sha256: 996fb879d5f093686b3c2093efadd7c555d5721c78627cdae4bab6a4c7b0e034
