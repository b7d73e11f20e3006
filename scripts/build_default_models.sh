#!/usr/bin/env bash
# Rebuild the shipped default models for the default simulated stage from nothing, reproducibly:
# collect -> identify -> train three networks per axis (seeds SEED, SEED+1, SEED+2; the optimizer uses their mean)
# -> one training generation (the networks trained further on runs of contours they optimised, the paper's 3.3.2).
# Same seed, same data, same models (CPU, one torch thread per axis) on one machine; on another CPU the C library's
# libm variants can differ in the last bit and the simulated data with them: models of the same quality, not the
# same bytes (models/README.md says what was measured).
#   scripts/build_default_models.sh [MODELS_DIR] [DATA_DIR]
# Takes about 1 h 30 min on 2 cores (collect 1.5-2.5 min, identify 1.5 min twice, each member's two axes trained in
# parallel 17-22 min, the generation's 240 contours 11 min and its further training 9 min, validation 2 min).
set -euo pipefail
models=${1:-models}
data=${2:-data/default}
seed=${SEED:-0}
export OPENBLAS_NUM_THREADS=1 OMP_NUM_THREADS=1 MKL_NUM_THREADS=1

precomp collect -o "$data" --minutes 300 --seed "$seed" --workers 2
# The training generation below optimised its contours with the joint order-4 model (identify chooses the order
# from the data, 8 on these data: docs/identification.md "The LTI model's order"), so generation 1's folder gets
# that one; the shipped lti.json is one model of 2 states per axis ("Per-axis models" there), since stop 29.
gen1="$data/models_generation_1"
mkdir -p "$gen1"
precomp identify "$data" -o "$gen1/lti.json" --order 4
precomp train "$data" -o "$gen1" --seed "$seed" --threads 1 --workers 2 --members 3
# generation 2 (docs/identification.md, "Training generations": a third was measured worse), half of its contours
# rectilinear (precomp/workflows/generations.toml); its contours' runs go to $models/generation_1/, which is not
# shipped. Run at 631cbc4 from the generation-1 networks, this step gave the shipped networks' weights bit for bit
# (only the recorded training times differ; models/README.md).
precomp train "$data" -o "$models" --seed "$seed" --workers 2 --generations 2 --initial-models "$gen1"
rm -rf "$models/generation_1"
# train copied generation 1's lti.json into $models: the shipped one replaces it
precomp identify "$data" -o "$models/lti.json" --per-axis --order 2
# the report beside the models (models/validation.json), whose part errors optimize prints
precomp validate-models --models "$models" --data "$data" --save
