#!/usr/bin/env bash
# Rebuild the shipped default models for the default simulated stage from nothing, reproducibly:
# collect -> identify -> train. Same seed, same data, same models (CPU, one torch thread).
#   scripts/build_default_models.sh [MODELS_DIR] [DATA_DIR]
# Takes about 20-30 minutes on 2 cores (collect ~1 min, identify ~1 min, train ~7-10 min per axis).
set -euo pipefail
models=${1:-models}
data=${2:-data/default}
seed=${SEED:-0}
export OPENBLAS_NUM_THREADS=1 OMP_NUM_THREADS=1 MKL_NUM_THREADS=1

precomp collect -o "$data" --minutes 60 --seed "$seed" --workers 2
precomp identify "$data" -o "$models/lti.json" --order 4
precomp train "$data" -o "$models" --seed "$seed" --threads 1
precomp validate-models --models "$models" --data "$data"
