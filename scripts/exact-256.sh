#!/usr/bin/env bash
# Exact lockstep at scale: `scenarios/swarm-64.toml` with 256 agents (radius 0.6 m) for
# 50 steps, one process per agent, against the in-process reference. Prints the run's
# result line and whether trajectories, costs and agents are equal to `simulate`'s bit
# for bit; exits non-zero when they are not or the run is not exact.
# Usage: scripts/exact-256.sh [AGENTS] [STEPS]   (builds release binaries; about a minute)
set -euo pipefail
cd "$(dirname "$0")/.."
agents=${1:-256}
steps=${2:-50}
cargo build --release --workspace -q
bin=target/release/coordinator
work=$(mktemp -d)
trap 'rm -rf "$work"' EXIT
# The file's own placement with more agents: `count` edited, not `--agents` (which
# would switch to random starts).
sed -e "s/^steps = 300/steps = $steps/" -e "s/^count = 64/count = $agents/" scenarios/swarm-64.toml > "$work/swarm.toml"
"$bin" simulate "$work/swarm.toml" --out "$work/sim" > /dev/null
start=$(date +%s.%N)
"$bin" run "$work/swarm.toml" --out "$work/run" --strict
end=$(date +%s.%N)
python3 -c "import sys; print(f'wall time {float(sys.argv[2]) - float(sys.argv[1]):.1f} s')" "$start" "$end"
for f in trajectories.csv costs.csv agents.csv; do
  cmp -s "$work/sim/$f" "$work/run/$f" || { echo "$f differs from simulate"; exit 1; }
done
echo "trajectories, costs and agents equal to simulate bit for bit"
