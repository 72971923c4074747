#!/usr/bin/env bash
# The price of distribution: steps per second of `coordinator run` (one process per
# agent over iceoryx2) against `coordinator simulate` (in process) on the same
# scenario, N = 4, 16, 64 everyone hearing everyone, N = 64, 256 with a 0.6 m radius and
# N = 16, 64, 256 with adaptive discovery, TVD-D1, with each agent's peer messages per step and the run's start-up and shut-down
# (`startup_seconds`, `shutdown_seconds` in summary.json); the latency of one message round, from the
# difference per step between TVD-D3 and TVD-D1 (two extra neighbour rounds); and the wall clock
# (`--clock wall`): the physics rate achieved against 1/dt, and H_tot against lockstep;
# and, as root, across hosts: two emulated machines (network namespaces with private shared
# memory, veth links to the coordinator's namespace) against one host, steps/s and one round.
# Usage: [PAIRS=K] scripts/bench-distributed.sh [hosts]   (builds release binaries; takes
# about 8 minutes with the default 3 pairs per price case; `hosts`: only the hosts case)
set -euo pipefail
cd "$(dirname "$0")/.."
cargo build --release --workspace -q
bin=target/release/coordinator
agent=$(pwd)/target/release/agent
pairs=${PAIRS:-3}
work=$(mktemp -d)
lab=covb$$
cleanup() {
  for k in 1 2; do ip netns pids "$lab$k" 2>/dev/null | xargs -r kill -9 2>/dev/null || true; done
  for k in 1 2; do ip netns del "$lab$k" 2>/dev/null || true; done
  ip link del "${lab}br" 2>/dev/null || true
  rm -rf "$work"
}
trap cleanup EXIT

scenario() { # N STEPS
  sed -e "s/^steps = 1500/steps = $2/" -e '/^\[agents\]/,/^\[/{/^starts/d}' scenarios/default.toml \
    | sed -e "s/^\[agents\]/[agents]\ncount = $1\nplacement = \"random\"/" > "$work/n$1.toml"
  echo "$work/n$1.toml"
}
step_seconds() { python3 -c "import json,sys; print(json.load(open(sys.argv[1]))['step_seconds'])" "$1/summary.json"; }
# One table row from the pairs of simulate and run folders of a case (PAIRS of each,
# alternated): the median of each column over the pairs, with the ratio's range: steps
# per second of each, their ratio, what a step of the run cost more than the reference's
# (`over us`, the median of the pairs' differences), the same ratio without the first step (where a run
# opens most of its links), the run's first step, the peer messages each agent sent per
# step, and the run's start-up and shut-down. One run per case is noisy on a shared
# 2-core machine (the same binary's wall time moves by +-15%); a ratio is taken within
# a pair, run right after its simulate. Then where the time went (summary.json's `cpu`):
# CPU per agent and step in the reference's step loop (`cpu sim`, us) and in the agent
# processes (`cpu run`), how often an agent slept per step (`sleeps`), and how many of the
# cores the run kept busy (`busy`).
row() { # LABEL DIR PAIRS (DIR holding sim-K and run-K for K = 1..PAIRS)
  python3 - "$1" "$2" "$3" <<'PY'
import json, statistics, sys
label, base, pairs = sys.argv[1], sys.argv[2], int(sys.argv[3])
med = statistics.median
later = lambda s: s["step_seconds"] - s.get("first_step_seconds", 0.0)
rows = []
for k in range(1, pairs + 1):
    a, b = (json.load(open(f"{base}/{w}-{k}/summary.json")) for w in ("sim", "run"))
    assert b["exact"], f"{label}: run {k} was not exact"
    steps = b["completed_steps"]
    rows.append(dict(steps=steps, sim=steps / a["step_seconds"], run=steps / b["step_seconds"],
                     ratio=b["step_seconds"] / a["step_seconds"], later=later(b) / later(a),
                     over=(b["step_seconds"] - a["step_seconds"]) / steps * 1e6,
                     first=b.get("first_step_seconds", 0.0),
                     per=b["traffic"]["peer_messages_sent"] / (b["agents"] * steps),
                     start=b["startup_seconds"], stop=b["shutdown_seconds"],
                     cpu_sim=a["cpu"]["agent_step_micros"], cpu_run=b["cpu"]["agent_step_micros"],
                     sleeps=b["cpu"]["sleeps_per_agent_step"], busy=b["cpu"]["busy_cores"]))
m = {k: med(r[k] for r in rows) for k in rows[0]}
ratios = sorted(r["ratio"] for r in rows)
spread = f"{ratios[0]:.2f}-{ratios[-1]:.2f}"
print(f"{label:>17} {rows[0]['steps']:6d} {m['sim']:11.1f} {m['run']:9.1f} {m['ratio']:6.2f} {spread:>11} {m['over']:8.1f} {m['later']:7.2f} "
      f"{m['first']:7.2f} {m['per']:9.1f} {m['start']:8.2f} {m['stop']:8.2f} "
      f"{m['cpu_sim']:7.1f} {m['cpu_run']:7.1f} {m['sleeps']:6.2f} {m['busy']:5.2f}")
PY
}
header() { printf '%17s %6s %11s %9s %6s %11s %8s %7s %7s %9s %8s %8s %7s %7s %6s %5s\n' case steps "simulate/s" "run/s" ratio "ratio range" "over us" "after 1" "1st s" "msgs/a/s" "start s" "stop s" "cpu sim" "cpu run" sleeps busy; }
# A price case: PAIRS alternated pairs of `simulate` and `run` of SCENARIO (CASE_PAIRS
# for this case alone; extra arguments go to both, RUN_ARGS to `run` alone), then its row.
price() { # LABEL TAG SCENARIO [ARGS...]
  local label=$1 tag=$2 scen=$3 n=${CASE_PAIRS:-$pairs}
  shift 3
  mkdir -p "$work/$tag"
  for k in $(seq 1 "$n"); do
    "$bin" simulate "$scen" "$@" --out "$work/$tag/sim-$k" > /dev/null
    # shellcheck disable=SC2086 # RUN_ARGS: words for `run` alone (e.g. --peers queues)
    "$bin" run "$scen" "$@" ${RUN_ARGS:-} --out "$work/$tag/run-$k" > /dev/null
  done
  row "$label" "$work/$tag" "$n"
}

# Across hosts: `run` on one host against `run --listen --hosts 2` with every agent on one
# of two namespaces; steps/s of each, and one message round from TVD-D3 - TVD-D1.
hosts_case() {
  if [ "$(id -u)" != 0 ]; then echo "across hosts: skipped (needs root for network namespaces)"; return; fi
  ip link add "${lab}br" type bridge && ip addr add 10.79.0.1/24 dev "${lab}br" && ip link set "${lab}br" up
  for k in 1 2; do
    ip netns add "$lab$k"
    ip link add "${lab}v$k" type veth peer name eth0 netns "$lab$k"
    ip link set "${lab}v$k" master "${lab}br" up
    ip -n "$lab$k" addr add "10.79.0.$((k + 1))/24" dev eth0
    ip -n "$lab$k" link set eth0 up && ip -n "$lab$k" link set lo up
  done
  "$bin" key new "$work/base.key" > /dev/null
  across() { # SCENARIO CONTROLLER OUT
    local port=$((17000 + RANDOM % 1000))
    for k in 1 2; do
      ip netns exec "$lab$k" unshare --mount --propagation private sh -c \
        "mount -t tmpfs tmpfs /dev/shm && exec $agent host --connect tcp/10.79.0.1:$port --key $work/base.key --name h$k --once" \
        2> "$3.h$k.log" &
    done
    "$bin" run "$1" --controller "$2" --listen "tcp/10.79.0.1:$port" --hosts 2 --key "$work/base.key" --out "$3" > /dev/null 2>"$3.log"
    wait
  }
  echo "across hosts (2 namespaces, veth, zenoh over TCP; against one host, same run):"
  printf '%17s %6s %12s %12s %6s %12s %12s\n' case steps "1 host /s" "2 hosts /s" ratio "round 1 us" "round 2 us"
  for spec in "4 600" "16 200"; do
    set -- $spec
    s=$(scenario "$1" "$2")
    for c in tvd-d1 tvd-d3; do
      "$bin" run "$s" --controller $c --out "$work/one-$c$1" > /dev/null
      across "$s" $c "$work/two-$c$1"
    done
    python3 - "$1" "$work" <<'PY'
import json, sys
n, work = int(sys.argv[1]), sys.argv[2]
s = lambda d: json.load(open(f"{work}/{d}/summary.json"))
o1, o3, t1, t3 = (s(f"{w}-{c}{n}") for w in ("one", "two") for c in ("tvd-d1", "tvd-d3"))
steps = o1["completed_steps"]
assert all(x["exact"] for x in (o1, o3, t1, t3)), "a run was not exact"
r1 = (o3["step_seconds"] - o1["step_seconds"]) / 2 / steps * 1e6
r2 = (t3["step_seconds"] - t1["step_seconds"]) / 2 / steps * 1e6
print(f"{'N = ' + str(n):>17} {steps:6d} {steps / o1['step_seconds']:12.1f} {steps / t1['step_seconds']:12.1f} "
      f"{o1['step_seconds'] / t1['step_seconds']:6.3f} {r1:12.1f} {r2:12.1f}")
PY
  done
}

echo "machine: $(nproc) cores, $(uname -m); $(date -u +%F)"
if [ "${1:-all}" = hosts ]; then hosts_case; exit 0; fi
echo "everyone hears everyone (TVD-D1; msgs/a/s: peer messages each agent sent per step;"
echo "medians of $pairs alternated pairs (N = 4: ${PAIRS4:-8}), PAIRS=K and PAIRS4=K to change; 'over us'"
echo "what a step of the run cost more than the reference's; steps enough that a case's first"
echo "step, where a run opens most of its links, weighs in as in a run of the scenario's length:"
echo "'after 1' leaves it out, '1st s' is its time; 'cpu sim' and 'cpu run' CPU us per agent and"
echo "step in the reference and in the agent processes, 'sleeps' an agent's sleeps per step,"
echo "'busy' the cores the run kept busy):"
header
# N = 4 takes seconds a pair and is the noisiest case (a step of about 100 us, where
# one stall of the machine's weighs most): PAIRS4 pairs (8 unless told), the others PAIRS.
for spec in "4 3000" "16 600" "64 300"; do
  set -- $spec
  if [ "$1" = 4 ]; then n=${PAIRS4:-8}; else n=$pairs; fi
  CASE_PAIRS=$n price "N = $1" "n$1" "$(scenario "$1" "$2")" --controller tvd-d1
done

echo
echo "0.6 m communication radius (scenarios/swarm-64.toml as it is, 300 steps, and its placement with more agents;"
echo "peer messages on boards, as by default, and for 64 on queues):"
header
for spec in "64 300" "256 300"; do
  set -- $spec
  sed -e "s/^steps = 300/steps = $2/" -e "s/^count = 64/count = $1/" scenarios/swarm-64.toml > "$work/swarm$1.toml"
  price "swarm N = $1" "swarm$1" "$work/swarm$1.toml"
done
# The same on queues (by default a run with a radius hands peer messages over on boards).
RUN_ARGS="--peers queues" price "swarm 64, queues" "swarmq64" "$work/swarm64.toml"

echo
echo "adaptive discovery (scenarios/swarm-64-adaptive.toml with more or fewer agents; exact cells):"
header
for spec in "16 300" "64 300" "256 300"; do
  set -- $spec
  sed -e "s/^steps = 300/steps = $2/" -e "s/^count = 64/count = $1/" scenarios/swarm-64-adaptive.toml > "$work/adaptive$1.toml"
  price "adaptive N = $1" "adaptive$1" "$work/adaptive$1.toml"
done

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

echo
echo "the wall clock (--clock wall, agents at 1x dt; physics rate against 1/dt, H_tot against lockstep):"
printf '%17s %6s %10s %10s %7s %9s %9s %7s\n' case steps "target Hz" "physics Hz" ratio "H wall" "H lock" ratio
for spec in "ideal-medium scenarios/ideal-medium.toml" "swarm-64 scenarios/swarm-64.toml"; do
  set -- $spec
  "$bin" run "$2" --clock wall --out "$work/wall-$1" > /dev/null
  "$bin" run "$2" --out "$work/lock-$1" > /dev/null
  python3 - "$1" "$work/wall-$1" "$work/lock-$1" <<'PY'
import json, sys
label, wall, lock = sys.argv[1:]
w, l = (json.load(open(f"{d}/summary.json")) for d in (wall, lock))
r = w["wall"]
print(f"{label:>17} {r['steps']:6d} {r['rate_hz_target']:10.2f} {r['physics_rate_hz']:10.2f} "
      f"{r['physics_rate_hz'] / r['rate_hz_target']:7.4f} {w['H_tot']:9.5f} {l['H_tot']:9.5f} {w['H_tot'] / l['H_tot']:7.4f}"
      f"  (late steps {r['late_steps']}, stale commands {100 * r['stale_command_fraction']:.1f}%)")
PY
done

echo
hosts_case
