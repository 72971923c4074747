#!/usr/bin/env bash
# A long soak of one process per agent, in two parts.
# 1. Seeded chaos kills with restarts, plus SIGSTOP pauses of random live agents (each
#    shorter than the health timeout), against the in-process reference: kills,
#    restarts, pauses, wall time, whether the run is exact and equal to `simulate` bit
#    for bit, and what was left behind.
# 2. Pauses longer than the health timeout (5 s here) on a short run: each must be
#    caught as a hung agent, and the run must still complete and leave nothing.
# Usage: scripts/soak.sh [AGENTS] [STEPS] [KILL_RATE]   (release build; a few minutes)
set -euo pipefail
cd "$(dirname "$0")/.."
agents=${1:-12}
steps=${2:-30000}
rate=${3:-0.004}
cargo build --release --workspace -q
bin=target/release/coordinator
work=$(mktemp -d)
trap 'rm -rf "$work"' EXIT
sed -e "s/^steps = 3000/steps = $steps/" scenarios/chaos.toml > "$work/soak.toml"
chaos=(--agents "$agents" --chaos-kill-rate "$rate" --chaos-restart-after 10 --chaos-min-alive 4)
# A random live agent's pid (the newest incarnation of an id that has not left).
live_pid() {
  python3 -c "import json,random,sys; a=[m for m in json.load(open(sys.argv[1])) if m['left_step'] is None]; print(random.choice(a)['pid'] if a else '')" "$1" 2> /dev/null || true
}

start=$(date +%s.%N)
"$bin" run "$work/soak.toml" "${chaos[@]}" --out "$work/run" > "$work/run.out" 2> "$work/run.err" &
coord=$!
pauses=0
until [ -s "$work/run/agents.json" ]; do sleep 0.1; done
while kill -0 "$coord" 2> /dev/null; do
  pid=$(live_pid "$work/run/agents.json")
  if [ -n "$pid" ] && kill -STOP "$pid" 2> /dev/null; then
    sleep "0.$((RANDOM % 8 + 1))"
    kill -CONT "$pid" 2> /dev/null || true
    pauses=$((pauses + 1))
  fi
  sleep 0.5
done
wait "$coord" || true
end=$(date +%s.%N)
name=$(python3 -c "import json,sys; print(json.load(open(sys.argv[1]))['name'])" "$work/run/run.json")
"$bin" simulate "$work/soak.toml" "${chaos[@]}" --out "$work/sim" > /dev/null

tail -1 "$work/run.out"
python3 - "$work/run" "$pauses" "$start" "$end" <<'PY'
import csv, json, sys
run, pauses, start, end = sys.argv[1], int(sys.argv[2]), float(sys.argv[3]), float(sys.argv[4])
ev = list(csv.DictReader(open(f"{run}/events.csv")))
count = lambda k: sum(1 for r in ev if r["event"] == k)
s = json.load(open(f"{run}/summary.json"))
print(f"agents {s['agents']}, steps {s['completed_steps']} of {s['steps']}, wall {end - start:.1f} s")
print(f"kills {count('kill')}, restarts {count('restart')}, pauses {pauses}, "
      f"hung agents caught {count('hung')}, deaths {count('dead')}, stalled waits {count('stalled')}")
print(f"exact {s['exact']}, degraded {s['degraded']}")
PY
same=yes
for f in trajectories.csv costs.csv agents.csv estimation.csv; do
  cmp -s "$work/sim/$f" "$work/run/$f" || { same=no; echo "$f differs from simulate"; }
done
echo "equal to simulate bit for bit: $same"
shm=$(ls /dev/shm | grep -c "cov_${name}_" || true)
procs=$(pgrep -fc "agent --run $work/run" || true)
echo "left behind: $shm shared-memory files, $procs agent processes"
[ "$same" = yes ] && [ "$shm" = 0 ] && [ "$procs" = 0 ]

echo
echo "part 2: pauses past the health timeout (5 s)"
sed -e "s/^steps = 3000/steps = 6000/" scenarios/chaos.toml | sed -e '/^\[faults.chaos\]/,$d' > "$work/hung.toml"
start=$(date +%s.%N)
"$bin" run "$work/hung.toml" --agents 8 --health-timeout-ms 5000 --out "$work/hung" > "$work/hung.out" 2> "$work/hung.err" &
coord=$!
until [ -s "$work/hung/agents.json" ]; do sleep 0.1; done
stopped=0
for _ in 1 2 3; do
  sleep 1
  pid=$(live_pid "$work/hung/agents.json")
  [ -n "$pid" ] && kill -STOP "$pid" 2> /dev/null && stopped=$((stopped + 1))
  sleep 6
done
wait "$coord" || true
end=$(date +%s.%N)
tail -1 "$work/hung.out"
name=$(python3 -c "import json,sys; print(json.load(open(sys.argv[1]))['name'])" "$work/hung/run.json")
python3 - "$work/hung" "$stopped" "$start" "$end" <<'PY'
import csv, json, sys
run, stopped, start, end = sys.argv[1], int(sys.argv[2]), float(sys.argv[3]), float(sys.argv[4])
ev = list(csv.DictReader(open(f"{run}/events.csv")))
s = json.load(open(f"{run}/summary.json"))
hung = sum(1 for r in ev if r["event"] == "hung")
print(f"stopped {stopped}, hung agents caught {hung}, steps {s['completed_steps']} of {s['steps']}, "
      f"wall {end - start:.1f} s, exact {s['exact']}")
PY
shm=$(ls /dev/shm | grep -c "cov_${name}_" || true)
procs=$(pgrep -fc "agent --run $work/hung" || true)
echo "left behind: $shm shared-memory files, $procs agent processes"
[ "$shm" = 0 ] && [ "$procs" = 0 ]
