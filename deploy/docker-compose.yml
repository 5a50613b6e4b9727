# A run on one Docker host: router, learner, two actors and the evaluator on a private network,
# on the secure bus (TLS with client certificates, the router's access control) with the run's
# credentials mounted as secrets. From the repository root:
#   docker build -f deploy/Dockerfile -t dynamite .    # or, offline: deploy/local-image.sh
#   dynamite credentials --out runs/compose/bus --host router
#   MINUTES=10 docker-compose -f deploy/docker-compose.yml up
# The same services as a Docker Swarm stack, across machines: deploy/stack.yml.
# The learner gives each actor a slot of ACTOR_ENVS env columns (seeds derive from it); an actor
# beyond the slots waits as a spare. A restarted learner continues from its newest checkpoint.
version: "3.8"

x-service: &service
  image: ${IMAGE:-dynamite}
  volumes:
    - ${RUNS_DIR:-../runs}:/work/runs
  networks: [dynamite]
  restart: on-failure

x-actor: &actor
  <<: *service
  depends_on: [learner]
  command: ["actor", "--run=${RUN:-compose}", "--connect=tls/router:7447", "--secure=/run/secrets"]
  secrets:
    - { source: ca, target: ca.pem }
    - { source: actor_cert, target: actor.pem }
    - { source: actor_key, target: actor.key }

services:
  router:
    <<: *service
    command: ["router", "--listen", "tls/0.0.0.0:7447", "--secure", "/run/secrets"]
    secrets:
      - { source: ca, target: ca.pem }
      - { source: router_cert, target: router.pem }
      - { source: router_key, target: router.key }
    # On loopback only: `dynamite watch --run compose --connect tls/127.0.0.1:7447
    # --secure runs/compose/bus` from this host.
    ports: ["127.0.0.1:${ROUTER_PORT:-7447}:7447"]

  learner:
    <<: *service
    depends_on: [router]
    command:
      - learner
      - --run=${RUN:-compose}
      - --connect=tls/router:7447
      - --secure=/run/secrets
      - --resume-if-any
      - --task=${TASK:-flat}
      - --model=${MODEL:-mlp}
      - --set=train.seed=${SEED:-1}
      - --set=ppo.n_envs=${N_ENVS:-512}
      - --set=dist.actor_envs=${ACTOR_ENVS:-256}
      - --set=train.iterations=${ITERATIONS:-1500}
      - --set=train.minutes=${MINUTES:-60}
      - --set=train.checkpoint_every=${CHECKPOINT_EVERY:-25}
      - --set=train.sim_threads=1
    secrets:
      - { source: ca, target: ca.pem }
      - { source: learner_cert, target: learner.pem }
      - { source: learner_key, target: learner.key }

  actor0: *actor
  actor1: *actor

  evaluator:
    <<: *service
    depends_on: [learner]
    command: ["evaluator", "--run=${RUN:-compose}", "--connect=tls/router:7447", "--secure=/run/secrets"]
    secrets:
      - { source: ca, target: ca.pem }
      - { source: evaluator_cert, target: evaluator.pem }
      - { source: evaluator_key, target: evaluator.key }

networks:
  dynamite: {}

# The run's credentials (`dynamite credentials --out runs/compose/bus --host router`); each
# service gets the authority's certificate and its own role's pair.
secrets:
  ca: { file: "${BUS:-../runs/compose/bus}/ca.pem" }
  router_cert: { file: "${BUS:-../runs/compose/bus}/router.pem" }
  router_key: { file: "${BUS:-../runs/compose/bus}/router.key" }
  learner_cert: { file: "${BUS:-../runs/compose/bus}/learner.pem" }
  learner_key: { file: "${BUS:-../runs/compose/bus}/learner.key" }
  actor_cert: { file: "${BUS:-../runs/compose/bus}/actor.pem" }
  actor_key: { file: "${BUS:-../runs/compose/bus}/actor.key" }
  evaluator_cert: { file: "${BUS:-../runs/compose/bus}/evaluator.pem" }
  evaluator_key: { file: "${BUS:-../runs/compose/bus}/evaluator.key" }
