#!/usr/bin/env bash
# The README's pictures, drawn again from fresh runs (release build):
#   docs/pictures/ideal-medium-<controller>.svg   arena.svg of each controller
#   docs/pictures/faults-kill-restart-<step>.svg  before, at and after the kill
#   docs/pictures/swarm-64.svg                    64 robots, radio radius 0.6 m
#   docs/results/faults-kill-restart.svg, chaos.svg, kcf-blackout-estimation.svg
# and prints the sizes of view.html and of the MCAP recording of ideal-medium and
# swarm-64. Usage: scripts/pictures.sh [WORKDIR] (default: a temporary folder).
set -euo pipefail
cd "$(dirname "$0")/.."
cargo build --release -q -p coordinator
bin=target/release/coordinator
work=${1:-$(mktemp -d)}
mkdir -p "$work" docs/pictures

for c in lloyd tvd-cortes tvd-d1; do
  $bin simulate scenarios/ideal-medium.toml --controller "$c" --out "$work/ideal-medium-$c" --force >/dev/null
  cp "$work/ideal-medium-$c/arena.svg" "docs/pictures/ideal-medium-$c.svg"
done

$bin simulate scenarios/faults-kill-restart.toml --out "$work/kill" --force >/dev/null
$bin view "$work/kill" --at 399,400,699 >/dev/null
for s in 399 400 699; do
  cp "$work/kill/arena-$s.svg" "docs/pictures/faults-kill-restart-$s.svg"
done
cp "$work/kill/cost.svg" docs/results/faults-kill-restart.svg

$bin simulate scenarios/swarm-64.toml --out "$work/swarm-64" --force >/dev/null
cp "$work/swarm-64/arena.svg" docs/pictures/swarm-64.svg

$bin simulate scenarios/chaos.toml --out "$work/chaos" --force >/dev/null
cp "$work/chaos/cost.svg" docs/results/chaos.svg
$bin simulate scenarios/kcf-blackout.toml --out "$work/kcf-blackout" --force >/dev/null
cp "$work/kcf-blackout/estimation.svg" docs/results/kcf-blackout-estimation.svg

size() { stat -c %s "$1" | awk '{ printf "%.2f MB", $1 / 1e6 }'; }
for run in ideal-medium-tvd-d1 swarm-64; do
  $bin view "$work/$run" >/dev/null
  $bin export "$work/$run" --mcap "$work/$run/run.mcap" >/dev/null
  echo "$run: view.html $(size "$work/$run/view.html"), run.mcap $(size "$work/$run/run.mcap")"
done
echo "runs in $work"
