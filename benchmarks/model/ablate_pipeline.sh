#!/usr/bin/env bash
# The pipeline ablation of the shipped model on the first 20 hard test_single bins: the network's own poses
# refined by ICP (--search-starts 0, one pass), the pose search with one pass, and the default (search,
# 3 passes: the recipe's eval step, ship_model.sh). Plus the first 10 bins, the scenes the PPF and FPFH
# baselines ran on:
#   slprnet eval --method ppf  --data data/test_single --limit 10 --threads 1 --out benchmarks/out/model/ppf_test_single
#   slprnet eval --method fpfh --data data/test_single --limit 10 --threads 1 --out benchmarks/out/model/fpfh_test_single
# Reports go to $OUT (default benchmarks/out/model, ignored by git).
set -euo pipefail
cd "$(dirname "$0")/../.."
SLPRNET=${SLPRNET:-.venv/bin/slprnet}
R=${OUT:-benchmarks/out/model}
"$SLPRNET" eval --data data/test_single --limit 20 --threads 2 --search-starts 0 --passes 1 --out "$R/ablation_network_icp"
"$SLPRNET" eval --data data/test_single --limit 20 --threads 2 --passes 1 --out "$R/ablation_search_1pass"
"$SLPRNET" eval --data data/test_single --limit 10 --threads 2 --out "$R/slprnet_test_single_10"
