# A run as a Docker Swarm stack: the router, the learner, the actors as one replicated service
# and the evaluator, on the stack's own overlay network, with the run's credentials as Docker
# secrets (TLS with client certificates and the router's access control, as on any secure bus).
#
#   dynamite credentials --out runs/swarm/bus --host router     # `router`: the service's name
#   docker swarm init                                           # once, on the manager
#   RUNS_DIR=$PWD/runs BUS=$PWD/runs/swarm/bus docker stack deploy -c deploy/stack.yml dynamite
#   docker service scale dynamite_actor=3                       # a third actor: a spare (below)
#   docker stack rm dynamite                                    # the checkpoints stay in runs/
#
# Every setting is an environment variable of `docker stack deploy` with the default shown;
# RUNS_DIR (mounted as the learner's and the evaluator's runs directory) and BUS (the
# credentials) have none and must be absolute paths on the manager. CONFIG is a TOML layer over
# the presets as the learner's container sees it (a file under RUNS_DIR is /work/runs/...). The image must be on every node (no registry here:
# `deploy/local-image.sh`, then `docker save dynamite | ssh NODE docker load`).
#
# Actors: the learner cuts the batch (N_ENVS env columns) into slots of ACTOR_ENVS columns and
# gives one to each actor that joins (its seeds derive from the columns). An actor beyond the
# slots is a spare: it asks again every 2 s and takes over the columns of the first actor that
# falls silent for the actor timeout, so a scaled-up service is admitted at once (the learner's
# metrics count it under `bus.spares`) and a killed actor's columns are back without waiting for
# its restart (`bus.slot_takeovers`).
#
# Networking: this uses no virtual IPs and no routing mesh (`endpoint_mode: dnsrr`, host-mode
# ports), which kernels without IP_VS lack: services find the router by its DNS name. The
# learner and the evaluator write into RUNS_DIR, so they run on a manager node (the one the
# stack is deployed from); actors and the router run anywhere.
version: "3.8"

x-service: &service
  image: ${IMAGE:-dynamite}
  networks: [bus]

x-restart: &restart
  restart_policy:
    condition: on-failure
    delay: 2s
    max_attempts: 5

services:
  router:
    <<: *service
    command: ["router", "--listen", "tls/0.0.0.0:7447", "--secure", "/run/secrets"]
    secrets:
      - { source: ca, target: ca.pem, mode: 0400 }
      - { source: router_cert, target: router.pem, mode: 0400 }
      - { source: router_key, target: router.key, mode: 0400 }
    ports:
      # For `dynamite watch --connect tls/<manager>:7447 --secure <bus>` from outside.
      - target: 7447
        published: ${ROUTER_PORT:-7447}
        protocol: tcp
        mode: host
    deploy:
      endpoint_mode: dnsrr
      restart_policy: { condition: any, delay: 2s }

  learner:
    <<: *service
    command:
      - learner
      - --run=${RUN:-swarm}
      - --runs-dir=/work/runs
      - --connect=tls/router:7447
      - --secure=/run/secrets
      # A restarted learner continues from its newest checkpoint.
      - --resume-if-any
      - --task=${TASK:-flat}
      - --model=${MODEL:-mlp}
      # A TOML layer over the presets, as the learner's container sees it (under /work/runs).
      - --config=${CONFIG:-/dev/null}
      - --set=train.seed=${SEED:-1}
      - --set=ppo.n_envs=${N_ENVS:-512}
      - --set=dist.actor_envs=${ACTOR_ENVS:-256}
      - --set=train.iterations=${ITERATIONS:-1500}
      - --set=train.minutes=${MINUTES:-0}
      - --set=train.checkpoint_every=${CHECKPOINT_EVERY:-25}
      - --set=train.sim_threads=${SIM_THREADS:-1}
    secrets:
      - { source: ca, target: ca.pem, mode: 0400 }
      - { source: learner_cert, target: learner.pem, mode: 0400 }
      - { source: learner_key, target: learner.key, mode: 0400 }
    volumes:
      - type: bind
        source: ${RUNS_DIR:?set RUNS_DIR to the runs directory}
        target: /work/runs
    deploy:
      endpoint_mode: dnsrr
      placement: { constraints: [node.role == manager] }
      <<: *restart

  actor:
    <<: *service
    command: ["actor", "--run=${RUN:-swarm}", "--connect=tls/router:7447", "--secure=/run/secrets"]
    secrets:
      - { source: ca, target: ca.pem, mode: 0400 }
      - { source: actor_cert, target: actor.pem, mode: 0400 }
      - { source: actor_key, target: actor.key, mode: 0400 }
    deploy:
      endpoint_mode: dnsrr
      replicas: ${ACTORS:-2}
      <<: *restart

  evaluator:
    <<: *service
    command: ["evaluator", "--run=${RUN:-swarm}", "--runs-dir=/work/runs", "--connect=tls/router:7447", "--secure=/run/secrets"]
    secrets:
      - { source: ca, target: ca.pem, mode: 0400 }
      - { source: evaluator_cert, target: evaluator.pem, mode: 0400 }
      - { source: evaluator_key, target: evaluator.key, mode: 0400 }
    volumes:
      - type: bind
        source: ${RUNS_DIR:?set RUNS_DIR to the runs directory}
        target: /work/runs
    deploy:
      endpoint_mode: dnsrr
      replicas: ${EVALUATORS:-1}
      placement: { constraints: [node.role == manager] }
      <<: *restart

networks:
  bus:
    driver: overlay

# The run's credentials (`dynamite credentials --out $BUS --host router`); each service gets the
# authority's certificate and its own role's pair, nothing else.
secrets:
  ca: { file: "${BUS:?set BUS to the credentials directory}/ca.pem" }
  router_cert: { file: "${BUS:?set BUS to the credentials directory}/router.pem" }
  router_key: { file: "${BUS:?set BUS to the credentials directory}/router.key" }
  learner_cert: { file: "${BUS:?set BUS to the credentials directory}/learner.pem" }
  learner_key: { file: "${BUS:?set BUS to the credentials directory}/learner.key" }
  actor_cert: { file: "${BUS:?set BUS to the credentials directory}/actor.pem" }
  actor_key: { file: "${BUS:?set BUS to the credentials directory}/actor.key" }
  evaluator_cert: { file: "${BUS:?set BUS to the credentials directory}/evaluator.pem" }
  evaluator_key: { file: "${BUS:?set BUS to the credentials directory}/evaluator.key" }
