#!/usr/bin/env bash
# `slprnet bench` against a fresh `slprnet serve` per pose profile, one after the other on the same machine,
# so the profiles' figures are side by side:
#
#   default      the shipped settings: the rotation stage's hypotheses, the uniform search as the fallback
#                of a part they leave scoring low, 3 passes
#   hypotheses   the rotation stage's hypotheses alone: SLPRNET_POSE_FALLBACK_SCORE=0
#   search       the uniform 73-start search of every part (v0.6): SLPRNET_POSE_ROTATION_STAGE=false
#   fast         the network-pose path: SLPRNET_POSE_SEARCH_STARTS=0 SLPRNET_POSE_ROTATION_STAGE=false
#                SLPRNET_POSE_PASSES=1
#   pick, pick_hypotheses, pick_search
#                those settings, each request a robot's pick request: the next part scoring >= 0.5, the
#                search stopping once it has it (--max-instances 1 --min-score 0.5 --stop-early)
#
#   bash benchmarks/service/bench_profiles.sh [OUT_PREFIX]   # writes OUT_PREFIX_{default,fast,pick}.json
#
# OUT_PREFIX defaults to benchmarks/out/service/bench (ignored by git).
#
# REQUESTS (default 2; a default-profile request takes ~25 s here) and STREAM_SECONDS (15) size the runs;
# PROFILES ("default fast") picks profiles; BENCH_ARGS adds `slprnet bench` options to every profile (e.g.
# --no-stream-tracking). The server inherits the environment, e.g. OMP_NUM_THREADS or SLPRNET_STREAM_TRACKING.
set -euo pipefail
cd "$(dirname "$0")/../.."
SLPRNET=${SLPRNET:-.venv/bin/slprnet}
PREFIX=${1:-benchmarks/out/service/bench}
REQUESTS=${REQUESTS:-2}
STREAM_SECONDS=${STREAM_SECONDS:-15}
PROFILES=${PROFILES:-"default hypotheses search pick pick_hypotheses pick_search"}
BENCH_ARGS=${BENCH_ARGS:-}
HTTP_PORT=${HTTP_PORT:-18000}
GRPC_PORT=${GRPC_PORT:-15051}

# bench_profile NAME "BENCH ARGS" [SERVER ENV...]
bench_profile() {
  local name=$1
  local bench_args=$2
  shift 2
  env "$@" SLPRNET_HTTP_PORT="$HTTP_PORT" SLPRNET_GRPC_PORT="$GRPC_PORT" SLPRNET_ACCESS_LOG=false \
    "$SLPRNET" serve > "/tmp/slprnet_bench_$name.log" 2>&1 &
  local server=$!
  # The server is ready once warm-up ran; a server that died is an error, not a wait until the deadline.
  for _ in $(seq 1 120); do
    if curl -sf "http://127.0.0.1:$HTTP_PORT/readyz" > /dev/null; then break; fi
    if ! kill -0 "$server" 2> /dev/null; then
      echo "server of profile $name exited; log: /tmp/slprnet_bench_$name.log" >&2
      exit 1
    fi
    sleep 1
  done
  mkdir -p "$(dirname "$PREFIX")"
  local tmp="$PREFIX.$name.partial"
  # $bench_args and $BENCH_ARGS are split into words on purpose: they hold several options.
  # shellcheck disable=SC2086
  if ! "$SLPRNET" bench --http "http://127.0.0.1:$HTTP_PORT" --grpc "127.0.0.1:$GRPC_PORT" \
    --requests "$REQUESTS" --warmup 1 --stream-seconds "$STREAM_SECONDS" $bench_args $BENCH_ARGS --json > "$tmp"; then
    kill "$server"
    wait "$server" || true
    rm -f "$tmp"
    echo "bench of profile $name failed" >&2
    exit 1
  fi
  kill "$server"
  wait "$server" || true
  mv "$tmp" "${PREFIX}_$name.json"
  echo "wrote ${PREFIX}_$name.json"
}

PICK="--max-instances 1 --min-score 0.5 --stop-early"
for profile in $PROFILES; do
  case $profile in
    default) bench_profile default "" ;;
    hypotheses) bench_profile hypotheses "" SLPRNET_POSE_FALLBACK_SCORE=0 ;;
    search) bench_profile search "" SLPRNET_POSE_ROTATION_STAGE=false ;;
    fast) bench_profile fast "" SLPRNET_POSE_SEARCH_STARTS=0 SLPRNET_POSE_ROTATION_STAGE=false SLPRNET_POSE_PASSES=1 ;;
    pick) bench_profile pick "$PICK" ;;
    pick_hypotheses) bench_profile pick_hypotheses "$PICK" SLPRNET_POSE_FALLBACK_SCORE=0 ;;
    pick_search) bench_profile pick_search "$PICK" SLPRNET_POSE_ROTATION_STAGE=false ;;
    *)
      echo "unknown profile $profile (default, hypotheses, search, fast, pick, pick_hypotheses, pick_search)" >&2
      exit 2
      ;;
  esac
done
