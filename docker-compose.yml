# Hindsight Planner on Docker: a Zenoh router, the planner service and N agent workers,
# all Zenoh clients of the router, multicast scouting off everywhere, on a secure fabric: mutual
# TLS, passwords and an access control, from the certificates the `pki` service makes. The N agents are ONE
# training group (one policy, gradients averaged by torch.distributed): each agent's torchrun
# meets the others at the `rendezvous` service, and they start once HP_GROUP_SIZE have arrived.
#
#   HP_GROUP_SIZE=4 docker compose up --build --scale agent=4
#
# Keep --scale and HP_GROUP_SIZE equal: with fewer agents the group waits for the missing ones;
# a lost or restarted agent stops the others, which wait (torchrun re-rendezvous) until it is back
# (restart: on-failure), then all resume from their checkpoints. A new size needs a new HP_GROUP_ID.
#
# Every setting is an environment variable with a default (HP_ENV=FetchPickAndPlace-v4
# docker compose up ...), and each one maps onto a flag of hp-planner / hp-worker / torchrun. The HP_*
# defaults are HP_ENV's preset (presets/fetch.toml for FetchPush-v4; tests/test_presets.py checks they agree);
# for another HP_ENV, `hp-run --env ID --print-config` shows its preset's values to set them to.
name: hindsight-planner

x-hp-image: &hp-image
  image: hindsight-planner:0.1.0
  build: .

services:
  pki:
    <<: *hp-image
    # The fabric's CA, a certificate, key and password per identity (router, planner, worker) and the
    # router's configuration (mutual TLS, passwords, the access control), in the `pki` volume. It makes only
    # what is missing: a restarted stack keeps its identities; to bring your own CA, put ca.pem and the
    # <identity>.pem/.key/.password files and users.txt in the volume before the first `up`.
    command: ["python", "-m", "launcher.certs", "--out", "/pki", "--prefix", "${HP_PREFIX:-hp}"]
    volumes:
      - pki:/pki
    restart: "no"

  router:
    # Pinned to the version of the eclipse-zenoh wheel our processes use (1.10.2).
    image: eclipse/zenoh:1.10.2
    # TLS only, with mutual authentication; every session also needs a user and password, and the access
    # control lets only the worker identity put episodes and only the planner serve subgoals and status.
    command: ["-c", "/pki/router.json5", "-l", "tls/0.0.0.0:7447", "--no-multicast-scouting", "--rest-http-port", "none"]
    volumes:
      - pki:/pki:ro
    depends_on:
      pki:
        condition: service_completed_successfully
    # Published on this host's loopback only. HP_ROUTER_BIND=0.0.0.0 opens it to the network: a client then
    # still needs a certificate of the fabric's CA and a password (hp-query --tls-ca ... --user worker ...).
    ports:
      - "${HP_ROUTER_BIND:-127.0.0.1}:${HP_ROUTER_PORT:-7447}:7447"
    # Healthy once it listens on its port (7447 = 0x1D17 in /proc/net/tcp: no probe connection, so no failed TLS
    # handshake in its log every interval); that it routes sessions is what the planner's healthcheck, a
    # status query through it, shows.
    healthcheck:
      test: ["CMD-SHELL", "grep -qE '^ *[0-9]+: [0-9A-F]+:1D17 [0-9A-F]+:0000 0A' /proc/net/tcp /proc/net/tcp6"]
      interval: 2s
      timeout: 5s
      retries: 30
    restart: unless-stopped

  planner:
    <<: *hp-image
    command:
      - hp-planner
      - --mode
      - client
      - --connect
      - tls/router:7447
      - --tls-ca
      - /pki/ca.pem
      - --tls-cert
      - /pki/planner.pem
      - --tls-key
      - /pki/planner.key
      - --user
      - planner
      - --password-file
      - /pki/planner.password
      - --prefix
      - ${HP_PREFIX:-hp}
      # None: each task's own, the paper's (2 for the Hand tasks' position + quaternion goals, 4 for the rest).
      - --k
      - "${HP_K:-None}"
      - --strategy
      - ${HP_STRATEGY:-route}
      - --warmup-episodes
      - "${HP_WARMUP_EPISODES:-50}"
      - --min-train-steps
      - "${HP_MIN_TRAIN_STEPS:-1000}"
      - --checkpoint-dir
      - /data/planner
      - --checkpoint-every
      - "${HP_CHECKPOINT_EVERY:-1000}"
      # idle: the planner's training only on CPU time nothing else wants (its queries never wait for it); normal
      # (the default here): it keeps its share beside agents on the same host, which would otherwise starve it.
      - --trainer-priority
      - ${HP_TRAINER_PRIORITY:-normal}
    volumes:
      - planner-data:/data
      - pki:/pki:ro
    # Healthy when it answers a status query through the router (so the router routes, too).
    healthcheck:
      test: ["CMD", "hp-query", "--status", "--connect", "tls/router:7447", "--prefix", "${HP_PREFIX:-hp}", "--timeout-s", "3",
             "--tls-ca", "/pki/ca.pem", "--tls-cert", "/pki/planner.pem", "--tls-key", "/pki/planner.key",
             "--user", "planner", "--password-file", "/pki/planner.password"]
      interval: 5s
      timeout: 15s
      retries: 24
      start_period: 20s
    depends_on:
      router:
        condition: service_healthy
    stop_signal: SIGTERM
    stop_grace_period: 60s
    restart: unless-stopped

  rendezvous:
    <<: *hp-image
    # The key-value store the agents' torchrun meets at (none of the identical replicas can host it).
    command: ["hp-worker", "rendezvous", "--port", "29400"]
    healthcheck:
      test: ["CMD", "python", "-c", "import socket; socket.create_connection(('127.0.0.1', 29400), 2)"]
      interval: 2s
      timeout: 5s
      retries: 30
    stop_signal: SIGTERM
    restart: unless-stopped

  agent:
    <<: *hp-image
    command:
      - torchrun
      - --nnodes=${HP_GROUP_SIZE:-2}
      - --nproc-per-node=1
      - --rdzv-backend=c10d
      - --rdzv-endpoint=rendezvous:29400
      - --rdzv-conf=is_host=false
      - --rdzv-id=${HP_GROUP_ID:-hp}
      - --max-restarts=${HP_GROUP_RESTARTS:-3}
      - -m
      - agent_worker
      - --env
      - ${HP_ENV:-FetchPush-v4}
      - --epochs
      - "${HP_EPOCHS:-50}"
      - --cycles
      - "${HP_CYCLES:-50}"
      - --planner
      - ${HP_PLANNER:-on}
      - --connect
      - tls/router:7447
      - --tls-ca
      - /pki/ca.pem
      - --tls-cert
      - /pki/worker.pem
      - --tls-key
      - /pki/worker.key
      - --user
      - worker
      - --password-file
      - /pki/worker.password
      - --prefix
      - ${HP_PREFIX:-hp}
      # -1: each replica derives its seed from its worker id (its container hostname).
      - --seed
      - "${HP_SEED:--1}"
      - --no-progress
    environment:
      # torchrun would otherwise hand its workers its own store, which keeps the addresses of a lost
      # member across restarts: the restarted group can then fail to form (pytorch/pytorch#135712).
      TORCH_DISABLE_SHARE_RDZV_TCP_STORE: "1"
    # Under torchrun the worker's id (and so its run directory) is <container hostname>-l0, which a
    # restart of the process or of the container keeps: it resumes its own checkpoint.
    working_dir: /runs
    volumes:
      - agent-runs:/runs
      - pki:/pki:ro
    # Agents start once the planner answers and the rendezvous accepts: none trains a first epoch
    # without plans because the planner was still loading.
    depends_on:
      planner:
        condition: service_healthy
      rendezvous:
        condition: service_healthy
    stop_signal: SIGTERM
    stop_grace_period: 60s
    # Not unless-stopped: an agent that finished its epochs exits 0 and stays down.
    restart: on-failure

volumes:
  planner-data:
  agent-runs:
  pki:
