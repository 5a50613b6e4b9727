#!/usr/bin/env bash
# The deployment, checked on a Docker host (CI runs it after the tests):
#  1. the image, built offline from a built binary (deploy/local-image.sh);
#  2. the compose experiment on the secure bus for a few iterations: the learner finishes with
#     whole batches and a checkpoint, the evaluator evaluates it;
#  3. a single-node swarm stack: with 2 actors training, the actor service is scaled 2 -> 3 (the
#     learner admits the third as a spare), then a slot holder's container is killed: the spare
#     takes over its columns and the batches are whole again; the learner's container is killed:
#     its restart resumes from the newest checkpoint; then the swarm is left.
# Usage: deploy/ci-docker.sh [BINARY]   (default: the binary `cargo test` built)
set -euo pipefail
cd "$(dirname "$0")/.."
bin="${1:-target/debug/dynamite}"
t_start=$SECONDS
work="$(mktemp -d /tmp/dynamite-docker-ci.XXXXXX)"
runs="$work/runs"
project=dynci
stack=dynci
swarm_made=0

# Debian's `docker-compose` or Docker's `docker compose` plugin, whichever is here.
compose() {
    if command -v docker-compose >/dev/null; then docker-compose "$@"; else docker compose "$@"; fi
}

say() { printf '[docker-ci %4ds] %s\n' $((SECONDS - t_start)) "$*"; }

cleanup() {
    compose -p "$project" -f deploy/docker-compose.yml down --remove-orphans >/dev/null 2>&1 || true
    docker stack rm "$stack" >/dev/null 2>&1 || true
    if [ "$swarm_made" = 1 ]; then docker swarm leave --force >/dev/null 2>&1 || true; fi
    rm -rf "$work" || true
}
trap cleanup EXIT

fail() {
    say "FAILED: $*"
    for f in "$runs"/*/metrics.jsonl; do [ -f "$f" ] && { echo "--- $f (last lines)"; tail -n 3 "$f"; }; done
    compose -p "$project" -f deploy/docker-compose.yml logs --tail=40 2>/dev/null || true
    for s in router learner actor; do docker service logs --tail 40 "${stack}_$s" 2>/dev/null || true; done
    exit 1
}

# The value of a jq-less path in the last line of a metrics file: python3 is on every machine.
last_metric() { # FILE EXPR (a Python expression over `m`, the last line's object)
    python3 - "$1" "$2" <<'PY'
import json, sys
# The newest line that parses: the learner may be writing the last one, or have been killed
# while writing it.
m = {}
for line in reversed(open(sys.argv[1]).read().splitlines()):
    try:
        m = json.loads(line)
        break
    except ValueError:
        continue
try:
    print(eval(sys.argv[2], {"m": m}))
except Exception:
    print("")
PY
}

# Waits up to $1 seconds for the shell condition $2.
wait_for() {
    local deadline=$((SECONDS + $1))
    until eval "$2"; do
        [ $SECONDS -lt $deadline ] || return 1
        sleep 2
    done
}

n_envs=64
actor_envs=32
whole=$((n_envs * 24))

say "image from $bin"
deploy/local-image.sh "$bin" >/dev/null
docker image inspect dynamite --format 'image {{.Id}} {{.Size}} bytes' | cut -c1-90

# --- 2. compose ---------------------------------------------------------------------------
say "compose: credentials and 3 iterations"
mkdir -p "$runs"
"$bin" credentials --out "$runs/compose/bus" --host router >/dev/null
export RUNS_DIR="$runs" BUS="$runs/compose/bus" ROUTER_PORT=17401
ITERATIONS=3 CHECKPOINT_EVERY=3 MINUTES=5 N_ENVS=$n_envs ACTOR_ENVS=$actor_envs \
    compose -p "$project" -f deploy/docker-compose.yml up -d || fail "compose up"
learner="$(compose -p "$project" -f deploy/docker-compose.yml ps -a -q learner)"
[ -n "$learner" ] || fail "compose: no learner container"
code="$(timeout 600 docker wait "$learner")" || fail "the compose learner did not finish in 10 min"
[ "$code" = 0 ] || fail "the compose learner exited with $code"
metrics="$runs/compose/metrics.jsonl"
[ "$(wc -l <"$metrics")" = 3 ] || fail "compose: $(wc -l <"$metrics") metrics lines, not 3"
[ "$(last_metric "$metrics" "m['batch_env_steps']")" = "$whole" ] || fail "compose: the last batch is not whole"
[ -f "$runs/compose/ckpt/v000003.safetensors" ] || fail "compose: no final checkpoint"
evaluator="$(compose -p "$project" -f deploy/docker-compose.yml ps -a -q evaluator)"
[ -n "$evaluator" ] || fail "compose: no evaluator container"
code="$(timeout 600 docker wait "$evaluator")" || fail "the compose evaluator did not finish"
[ "$code" = 0 ] || fail "the compose evaluator exited with $code"
[ -f "$runs/compose/eval/v000003.json" ] || fail "compose: the final checkpoint was not evaluated"
say "compose: 3 whole batches of $whole env steps, checkpoint v000003 evaluated"
compose -p "$project" -f deploy/docker-compose.yml down --remove-orphans >/dev/null 2>&1

# --- 3. swarm -------------------------------------------------------------------------------
if [ "$(docker info --format '{{.Swarm.LocalNodeState}}')" != active ]; then
    docker swarm init --advertise-addr 127.0.0.1 >/dev/null 2>&1 || docker swarm init >/dev/null
    swarm_made=1
fi
say "swarm: stack with 2 actors"
"$bin" credentials --out "$runs/swarm/bus" --host router >/dev/null
export BUS="$runs/swarm/bus" ROUTER_PORT=17402
RUN=swarm ITERATIONS=100000 CHECKPOINT_EVERY=5 N_ENVS=$n_envs ACTOR_ENVS=$actor_envs ACTORS=2 EVALUATORS=0 \
    docker stack deploy -c deploy/stack.yml "$stack" >/dev/null || fail "stack deploy"
metrics="$runs/swarm/metrics.jsonl"
lines() { [ -f "$metrics" ] && wc -l <"$metrics" || echo 0; }
wait_for 300 '[ "$(lines)" -ge 3 ]' || fail "swarm: no 3 iterations in 5 min"
[ "$(last_metric "$metrics" "m['batch_env_steps']")" = "$whole" ] || fail "swarm: the batch is not whole"

say "swarm: scale the actors 2 -> 3"
docker service scale --detach "${stack}_actor=3" >/dev/null
wait_for 120 '[ "$(last_metric "$metrics" "m[\"bus\"][\"spares\"]")" = 1 ]' || fail "swarm: the third actor is no spare"
say "swarm: the learner admitted the third actor as a spare"

holder="$(docker ps -q -f "name=${stack}_actor.1." | head -n 1)"
[ -n "$holder" ] || fail "swarm: no container of actor task 1"
docker kill "$holder" >/dev/null
say "swarm: killed actor task 1 ($holder)"
wait_for 180 '[ "$(last_metric "$metrics" "m[\"bus\"][\"slot_takeovers\"]")" -ge 1 ] 2>/dev/null' \
    || fail "swarm: no spare took over the killed actor's columns"
at_takeover="$(lines)"
wait_for 120 '[ "$(lines)" -ge $((at_takeover + 3)) ]' || fail "swarm: training stopped after the take-over"
[ "$(last_metric "$metrics" "m['batch_env_steps']")" = "$whole" ] || fail "swarm: the batch is not whole after the take-over"
[ "$(last_metric "$metrics" "len(m['bus']['contributors'])")" = 2 ] || fail "swarm: not 2 contributors"
wait_for 120 '[ "$(last_metric "$metrics" "m[\"bus\"][\"spares\"]")" = 1 ]' \
    || fail "swarm: the restarted actor did not come back as a spare"
say "swarm: a spare took over, batches whole ($whole env steps, 2 contributors), the restarted actor is the new spare"
learner="$(docker ps -q -f "name=${stack}_learner.1." | head -n 1)"
[ -n "$learner" ] || fail "swarm: no container of the learner"
before="$(last_metric "$metrics" "m['iteration']")"
docker kill "$learner" >/dev/null
say "swarm: killed the learner at iteration $before"
# (grep without -q: an early exit would fail docker's write and, under pipefail, the check)
wait_for 180 'docker service logs "${stack}_learner" 2>&1 | grep "resuming from its newest checkpoint" >/dev/null' \
    || fail "swarm: the restarted learner did not resume"
wait_for 180 '[ "$(last_metric "$metrics" "m[\"iteration\"]")" -gt "$before" ] 2>/dev/null' \
    || fail "swarm: no iteration after the learner's restart"
[ "$(last_metric "$metrics" "m['batch_env_steps']")" = "$whole" ] || fail "swarm: the batch is not whole after the learner's restart"
say "swarm: the restarted learner resumed from its checkpoint and trains on whole batches (iteration $(last_metric "$metrics" "m['iteration']"))"
say "metrics: $(last_metric "$metrics" "{k: m['bus'][k] for k in ('actors_live', 'spares', 'slot_takeovers')} | {'iteration': m['iteration']}")"
docker stack rm "$stack" >/dev/null
say "done"
