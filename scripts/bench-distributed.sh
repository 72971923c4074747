#!/usr/bin/env bash
# The price of distribution: steps per second of `coordinator run` (one process per
# agent over iceoryx2) against `coordinator simulate` (in process) on the same
# scenario, N = 4, 16, 64, TVD-D1; and the latency of one message round, from the
# difference per step between TVD-D3 and TVD-D1 (two extra neighbour rounds).
# Usage: scripts/bench-distributed.sh   (builds release binaries; takes a few minutes)
set -euo pipefail
cd "$(dirname "$0")/.."
cargo build --release --workspace -q
bin=target/release/coordinator
work=$(mktemp -d)
trap 'rm -rf "$work"' EXIT

scenario() { # N STEPS
  sed -e "s/^steps = 1500/steps = $2/" -e '/^\[agents\]/,/^\[/{/^starts/d}' scenarios/default.toml \
    | sed -e "s/^\[agents\]/[agents]\ncount = $1\nplacement = \"random\"/" > "$work/n$1.toml"
  echo "$work/n$1.toml"
}
step_seconds() { python3 -c "import json,sys; print(json.load(open(sys.argv[1]))['step_seconds'])" "$1/summary.json"; }

echo "machine: $(nproc) cores, $(uname -m); $(date -u +%F)"
printf '%4s %6s %12s %12s %8s\n' N steps "simulate/s" "run/s" "ratio"
for spec in "4 600" "16 300" "64 60"; do
  set -- $spec
  s=$(scenario "$1" "$2")
  "$bin" simulate "$s" --controller tvd-d1 --out "$work/sim$1" > /dev/null
  "$bin" run "$s" --controller tvd-d1 --out "$work/run$1" > /dev/null
  a=$(step_seconds "$work/sim$1"); b=$(step_seconds "$work/run$1")
  python3 -c "import sys; n,st,a,b=int(sys.argv[1]),int(sys.argv[2]),float(sys.argv[3]),float(sys.argv[4]); print(f'{n:4d} {st:6d} {st/a:12.1f} {st/b:12.1f} {b/a:8.2f}')" "$1" "$2" "$a" "$b"
done

echo
echo "N = 64 with a 0.6 m communication radius (scenarios/swarm-64.toml, 100 steps):"
sed -e 's/^steps = 300/steps = 100/' scenarios/swarm-64.toml > "$work/swarm.toml"
"$bin" simulate "$work/swarm.toml" --out "$work/swsim" > /dev/null
"$bin" run "$work/swarm.toml" --out "$work/swrun" > /dev/null
python3 -c "import sys; st,a,b=100,float(sys.argv[1]),float(sys.argv[2]); print(f'  {st/a:12.1f} {st/b:12.1f} {b/a:8.2f}  (simulate/s, run/s, ratio)')" \
  "$(step_seconds "$work/swsim")" "$(step_seconds "$work/swrun")"

echo
echo "one message round (per step, (TVD-D3 - TVD-D1) / 2, run minus simulate):"
for spec in "4 600" "16 300" "64 60"; do
  set -- $spec
  s=$(scenario "$1" "$2")
  for c in tvd-d1 tvd-d3; do
    "$bin" run "$s" --controller $c --out "$work/r$c$1" > /dev/null
    "$bin" simulate "$s" --controller $c --out "$work/s$c$1" > /dev/null
  done
  python3 - "$1" "$2" "$(step_seconds "$work/rtvd-d1$1")" "$(step_seconds "$work/rtvd-d3$1")" \
    "$(step_seconds "$work/stvd-d1$1")" "$(step_seconds "$work/stvd-d3$1")" <<'PY'
import sys
n, steps = int(sys.argv[1]), int(sys.argv[2])
r1, r3, s1, s3 = map(float, sys.argv[3:])
round_us = ((r3 - r1) - (s3 - s1)) / 2 / steps * 1e6
print(f"  N = {n:3d}: {round_us:8.1f} us per round")
PY
done
