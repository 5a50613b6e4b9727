# A run on one Docker host: router, learner, two actors and the evaluator on a private network.
# From the repository root:
#   docker build -f deploy/Dockerfile -t dynamite .
#   MINUTES=10 docker-compose -f deploy/docker-compose.yml up
# (without registry access: `cargo build --release && deploy/local-image.sh` builds the image
# from the local binary instead.)
# The learner gives each actor a slot of dist.actor_envs env columns (seeds derive from it); an
# actor beyond the slots waits as a spare. The services speak plain TCP on the private network
# here; across machines use the secure recipe of the README (dynamite credentials, --secure).
x-service: &service
  image: dynamite
  volumes:
    - ../runs:/work/runs
  networks: [dynamite]
  restart: on-failure

services:
  router:
    <<: *service
    command: ["router", "--listen", "tcp/0.0.0.0:7447"]
    ports: ["7447:7447"]

  learner:
    <<: *service
    depends_on: [router]
    command:
      - learner
      - --run=compose
      - --connect=tcp/router:7447
      - --task=flat
      - --model=mlp
      - --set=dist.actor_envs=256
      - --set=train.sim_threads=1
      - --set=train.minutes=${MINUTES:-60}

  actor0:
    <<: *service
    depends_on: [learner]
    command: ["actor", "--run=compose", "--connect=tcp/router:7447", "--index=0"]

  actor1:
    <<: *service
    depends_on: [learner]
    command: ["actor", "--run=compose", "--connect=tcp/router:7447", "--index=1"]

  evaluator:
    <<: *service
    depends_on: [learner]
    command: ["evaluator", "--run=compose", "--connect=tcp/router:7447"]

networks:
  dynamite: {}
