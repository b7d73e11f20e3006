#!/usr/bin/env bash
# Rebuild the shipped default models for the default simulated stage from nothing, reproducibly:
# collect -> identify -> train three networks per axis (seeds SEED, SEED+1, SEED+2; the optimizer uses their mean).
# Same seed, same data, same models (CPU, one torch thread per axis) on one machine; on another CPU the C library's
# libm variants can differ in the last bit and the simulated data with them: models of the same quality, not the
# same bytes (models/README.md says what was measured).
#   scripts/build_default_models.sh [MODELS_DIR] [DATA_DIR]
# Takes about 1 h 10 min on 2 cores (collect 1.5-2.5 min, identify 1.5 min, each member's two axes trained in
# parallel 17-22 min, validation 1 min).
set -euo pipefail
models=${1:-models}
data=${2:-data/default}
seed=${SEED:-0}
export OPENBLAS_NUM_THREADS=1 OMP_NUM_THREADS=1 MKL_NUM_THREADS=1

precomp collect -o "$data" --minutes 300 --seed "$seed" --workers 2
# --order 4: the order every shipped result was measured with (identify now chooses the order from the data, 8 on
# these data; docs/identification.md "The LTI model's order" has what that changes)
precomp identify "$data" -o "$models/lti.json" --order 4
precomp train "$data" -o "$models" --seed "$seed" --threads 1 --workers 2 --members 3
precomp validate-models --models "$models" --data "$data"
