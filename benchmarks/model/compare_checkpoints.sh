#!/usr/bin/env bash
# Two checkpoints side by side in one run, on the same bins and settings (one pass, the first $LIMIT hard
# bins of each test split, pose search on; and the network's own poses with ICP only):
#
#   bash benchmarks/model/compare_checkpoints.sh NAME=CKPT [NAME=CKPT ...]
#   bash benchmarks/model/compare_checkpoints.sh v0.2=runs/shipped-v2/checkpoints/best.pt v0.3=runs/shipped-v3/checkpoints/last.pt
#
# Reports go to $OUT/<NAME>_<variant>/ (default benchmarks/out/model/compare, ignored by git); one summary
# line per report at the end.
set -euo pipefail
cd "$(dirname "$0")/../.."
SLPRNET=${SLPRNET:-.venv/bin/slprnet}
LIMIT=${LIMIT:-10}
OUT=${OUT:-benchmarks/out/model/compare}
[[ $# -ge 1 ]] || { echo "usage: $0 NAME=CKPT [NAME=CKPT ...]" >&2; exit 2; }
for pair in "$@"; do
  [[ "$pair" == *=* && -f "${pair#*=}" ]] || { echo "not NAME=CKPT with an existing file: $pair" >&2; exit 2; }
done
run() {
  "$SLPRNET" eval --model "$2" --data "data/$3" --limit "$LIMIT" --passes 1 --threads 2 --no-plots \
    --out "$OUT/$1" "${@:4}" > /dev/null
}
for pair in "$@"; do
  name=${pair%%=*} ckpt=${pair#*=}
  run "${name}_single" "$ckpt" test_single
  run "${name}_mixed" "$ckpt" test_mixed
  run "${name}_single_network" "$ckpt" test_single --search-starts 0
done
for pair in "$@"; do
  name=${pair%%=*}
  for variant in single mixed single_network; do
    .venv/bin/python -c "import json,sys; r=json.load(open(sys.argv[1])); print(f\"{sys.argv[2]:28s} AP {r['mean_ap']:.3f}  \" + ' '.join(f\"{k} {v['ap']:.3f}\" for k, v in r['objects'].items()) + f\"  {r['seconds_per_scene']:.1f} s/bin\")" \
      "$OUT/${name}_${variant}/report.json" "${name}_${variant}"
  done
done
