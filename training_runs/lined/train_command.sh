#!/bin/bash
# Fine-tune of the shipped default (step 400 of training_runs/conditioned) with lined streets
# added and the standing windows left out (--min-step 0.1 = pipeline.STANDING_STEP: the pipeline
# predicts those without the network). Run from the repository root; pass --resume CKPT to go on.
T=""
for s in 101 102 103 104 105 106 107 108; do T="$T --train sim:seed=$s,scans=60"; done
for s in 121 122 123 124 125 126 127 128; do T="$T --train sim:seed=$s,scans=60,vary=1"; done
for s in 130 134 135 143 149 156 157 158; do T="$T --train sim:seed=$s,scans=60"; done
for s in 401 402 403 404 405 406 407 408; do T="$T --train sim:seed=$s,scans=60,scene=lined"; done
V="--val sim:seed=1,scans=30 --val sim:seed=2,scans=30 --val sim:seed=167,scans=60 --val sim:seed=409,scans=60,scene=lined"
exec .venv/bin/python -m pcpnet_ros.cli.train $T $V --val-windows 16 \
  --init training_runs/conditioned/pcpnet_conditioned_step400_weights.ckpt \
  --prior-poses kiss_icp --min-step 0.1 --lr 5e-4 --max-grad-norm 1.0 --chamfer-weight 1 \
  --out /work/runs/lined --max-steps 600 --val-every 100 --checkpoint-every 50 --threads 2 \
  --no-export "$@"
