# Mixed run 3 (2026-12-15, session 3, finished): from the shipped weights of session 2 (commit
# 98e592e, zipmvs_ros/weights/zipmvs.pt), with 7-Scenes read through its colour camera's intrinsics
# and depth registered onto the colour grid (data/sevenscenes.py; sessions 1-2 trained on 7-Scenes
# with the depth camera's K for the colour images). runs/mixed/cache holds the 800 synthetic 384x512
# training scenes (rendered on first use). As run: steps was 8000 until step 200 and 5600 until
# step 300 (before any decay, so the schedule equals a plain 5000-step run); steps 150-200 ran with
# threads 2 (no faster than 1).
# Run from the repository root as: OMP_WAIT_POLICY=PASSIVE nice -n 5 zipmvs-train --config docs/training/mixed3/config.yaml
# Its checkpoints were never committed (config, logs and best.json are the record).
run-dir: runs/mixed3
steps: 5000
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
processes: 1
workers: 1
seed: 5
checkpoint-every: 50
init: runs/mixed3/init.pt
export: null
no-progress: true
verbose: false
init-weights:
  commit: 98e592e0a2c421ebea402ee3bd8f75dc9f14eb58
  path: zipmvs_ros/weights/zipmvs.pt
  sha256: 8f270d03b29e90339a2f04ae576df61b977b74ea22447bf28209a60f7d1477f0
