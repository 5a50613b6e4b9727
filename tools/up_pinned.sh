#!/usr/bin/env bash
# `dynamite up` with its actor processes pinned to core 0 and its learner to core 1, as an
# actor machine and a learner machine would be, then the run's median env steps/s and phase
# times over iterations 3 onward (BENCHMARKS.md, "Actors and learner on separate cores").
#   tools/up_pinned.sh BINARY RUN [--set key=value ...]     (MINUTES, default 3; RUNS_DIR, default runs)
# Threads started after the pinning inherit it; the script re-pins three times to be sure.
set -uo pipefail
bin=$1; run=$2; shift 2
runs_dir=${RUNS_DIR:-runs}
rm -rf "${runs_dir:?}/$run"
"$bin" up --run "$run" --runs-dir "$runs_dir" --insecure --no-evaluator --minutes "${MINUTES:-3}" --plain "$@" \
  > "$runs_dir/$run.out" 2>&1 &
up=$!
pin() {
  for p in $actors; do taskset -a -c -p 0 "$p" > /dev/null 2>&1; done
  taskset -a -c -p 1 "$learner" > /dev/null 2>&1
}
learner=""; actors=""
for _ in $(seq 1 120); do
  sleep 1
  learner=$(pgrep -f " learner --run $run " | head -n1)
  actors=$(pgrep -f " actor --run $run " | tr '\n' ' ')
  if [[ -n "$learner" && $(wc -w <<<"$actors") -ge 2 ]]; then pin; echo "learner $learner on core 1, actors $actors on core 0"; break; fi
done
[[ -n "$learner" ]] || echo "the learner did not start" >&2
for _ in 1 2 3; do sleep 10; pin; done
wait $up
python3 - "$runs_dir/$run/metrics.jsonl" <<'PY'
import json, statistics as st, sys
lines = [json.loads(l) for l in open(sys.argv[1])]
lines = [l for l in lines if l["iteration"] > 2]
med = lambda key: st.median((l.get(key) or 0.0) for l in lines)
print(f"iterations {len(lines)}: env steps/s {med('env_steps_per_s'):.0f}, sim {med('time_sim_s'):.2f} s, "
      f"inference {med('time_inference_s'):.2f} s, update {med('time_update_s'):.2f} s, waiting {med('time_waiting_s'):.2f} s")
PY
