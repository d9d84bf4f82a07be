# Hindsight Planner on Docker: a Zenoh router, the planner service and N agent workers,
# all Zenoh clients of the router, multicast scouting off everywhere.
#
#   docker compose up --build --scale agent=4
#
# Every setting is an environment variable with a default (HP_ENV=FetchPickAndPlace-v4
# docker compose up ...), and each one maps onto a flag of hp-planner / hp-worker.
name: hindsight-planner

x-hp-image: &hp-image
  image: hindsight-planner:0.1.0
  build: .

services:
  router:
    # Pinned to the version of the eclipse-zenoh wheel our processes use (1.10.2).
    image: eclipse/zenoh:1.10.2
    command: ["-l", "tcp/0.0.0.0:7447", "--no-multicast-scouting", "--rest-http-port", "none"]
    ports:
      - "${HP_ROUTER_PORT:-7447}:7447"
    restart: unless-stopped

  planner:
    <<: *hp-image
    command:
      - hp-planner
      - --mode
      - client
      - --connect
      - tcp/router:7447
      - --prefix
      - ${HP_PREFIX:-hp}
      - --k
      - "${HP_K:-4}"
      - --strategy
      - ${HP_STRATEGY:-time}
      - --warmup-episodes
      - "${HP_WARMUP_EPISODES:-500}"
      - --checkpoint-dir
      - /data/planner
    volumes:
      - planner-data:/data
    depends_on:
      - router
    stop_signal: SIGTERM
    stop_grace_period: 60s
    restart: unless-stopped

  agent:
    <<: *hp-image
    command:
      - hp-worker
      - --env
      - ${HP_ENV:-FetchPush-v4}
      - --epochs
      - "${HP_EPOCHS:-50}"
      - --planner
      - ${HP_PLANNER:-on}
      - --connect
      - tcp/router:7447
      - --prefix
      - ${HP_PREFIX:-hp}
      # -1: each replica derives its seed from its worker id (its container hostname).
      - --seed
      - "${HP_SEED:--1}"
      - --no-progress
    working_dir: /runs
    volumes:
      - agent-runs:/runs
    depends_on:
      - router
      - planner
    stop_signal: SIGTERM
    stop_grace_period: 60s

volumes:
  planner-data:
  agent-runs:
