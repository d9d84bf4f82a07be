# Hindsight Planner on Docker: a Zenoh router, the planner service and a training group of agent workers,
# all Zenoh clients of the router, multicast scouting off everywhere, on a secure fabric: mutual
# TLS, passwords and an access control, from the certificates the `pki` service makes; each service
# sees only its own identity's files and runs as its own user (docs/security.md). The agents are ONE
# training group (one policy, gradients averaged by torch.distributed): each agent's torchrun
# meets the others at the `rendezvous` service, and they start once all of them have arrived.
#
#   docker compose up --build                     # this file: a group of 2 (agent-0, agent-1)
#
# Each agent is a service of its own, with its own identity (its worker id) and volumes. For another group
# size, write the file for N agents (the same services, N agents, torchrun's --nnodes=N) and use it instead:
#
#   python -m launcher.compose --agents 4 > docker-compose.agents.yml
#   docker compose -f docker-compose.agents.yml up --build
#
# A lost or restarted agent stops the others, which wait (torchrun re-rendezvous) until it is back
# (restart: on-failure), then all resume from their checkpoints. A group that ended (it finished its epochs,
# or a member gave up after its restarts) has closed its rendezvous: an agent started into it again exits 0
# with a message (`hp-worker torchrun`), not a restart loop; `docker compose restart rendezvous` opens it again.
#
# Every setting is an environment variable with a default (HP_ENV=FetchPickAndPlace-v4
# docker compose up ...), and each one maps onto a flag of hp-planner / hp-worker / torchrun. The HP_*
# defaults are HP_ENV's preset (presets/fetch.toml for FetchPush-v4; tests/test_presets.py checks they agree);
# for another HP_ENV, `hp-run --env ID --print-config` shows its preset's values to set them to.
name: hindsight-planner

x-hp-image: &hp-image
  image: hindsight-planner:0.1.0
  build: .
  # No process gains privileges (setuid binaries, file capabilities) and none keeps a Linux capability:
  # an exploited service is an unprivileged user with its own files only.
  security_opt: ["no-new-privileges:true"]
  cap_drop: [ALL]

x-hp-agent: &hp-agent
  <<: *hp-image
  environment:
    # torchrun would otherwise hand its workers its own store, which keeps the addresses of a lost
    # member across restarts: the restarted group can then fail to form (pytorch/pytorch#135712).
    TORCH_DISABLE_SHARE_RDZV_TCP_STORE: "1"
    # an agent's user (10100 + i) has no home in the image
    HOME: /tmp
  # The worker's run directory is runs/<env>-<planner>-<worker id> in its /runs volume, which a restart of the
  # process (torchrun) or of the container keeps: it resumes its own checkpoint.
  working_dir: /runs
  # Agents start once the planner answers and the rendezvous accepts: none trains a first epoch
  # without plans because the planner was still loading.
  depends_on:
    planner:
      condition: service_healthy
    rendezvous:
      condition: service_healthy
  stop_signal: SIGTERM
  stop_grace_period: 60s
  # Not unless-stopped: an agent that finished its epochs, or found its group's rendezvous closed (hp-worker
  # torchrun: torchrun, which says so and exits 0 there), exits 0 and stays down.
  restart: on-failure

services:
  pki:
    <<: *hp-image
    # The fabric's CA (its key in pki-ca, which only this service mounts) and, per identity (router, planner,
    # each agent, hp-query), a certificate, key and password in a volume of its own, owned by the user the service
    # of that identity runs as; the router's also holds users.txt and its configuration (mutual TLS, passwords,
    # the access control). Each service mounts only its own identity's volume. At every start it keeps what is
    # there and issues again a certificate that is missing or has under 30 days left (docs/security.md).
    command: ["python", "-m", "launcher.certs", "--out", "/pki", "--prefix", "${HP_PREFIX:-hp}",
              "--owners", "router:10010", "planner:10001", "hp-query:10003", "agent-0:10100", "agent-1:10101",
              "--worker-identities", "agent-0", "agent-1"]
    # root, to hand each identity's files to its service's user; only the capabilities that takes
    user: "0:0"
    cap_add: [CHOWN, DAC_OVERRIDE, FOWNER]
    volumes:
      - pki-ca:/pki/ca
      - pki-router:/pki/router
      - pki-planner:/pki/planner
      - pki-query:/pki/hp-query
      - pki-agent-0:/pki/agent-0
      - pki-agent-1:/pki/agent-1
    restart: "no"

  router:
    # Pinned to the version of the eclipse-zenoh wheel our processes use (1.10.2).
    image: eclipse/zenoh:1.10.2
    # TLS only, with mutual authentication; every session also needs a user and password, and the access
    # control lets only the agents put episodes (each announces and serves its own worker id only) and only
    # the planner serve subgoals and status.
    command: ["-c", "/pki/router/router.json5", "-l", "tls/0.0.0.0:7447", "--no-multicast-scouting", "--rest-http-port", "none"]
    user: "10010:10010"
    security_opt: ["no-new-privileges:true"]
    cap_drop: [ALL]
    volumes:
      - pki-router:/pki/router:ro
    depends_on:
      pki:
        condition: service_completed_successfully
    # Published on this host's loopback only. HP_ROUTER_BIND=0.0.0.0 opens it to the network: a client then
    # still needs a certificate of the fabric's CA and its password (hp-query --tls-ca ... --user hp-query ...).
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
      - /pki/planner/ca.pem
      - --tls-cert
      - /pki/planner/planner.pem
      - --tls-key
      - /pki/planner/planner.key
      - --user
      - planner
      - --password-file
      - /pki/planner/planner.password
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
    user: "10001:10001"
    volumes:
      - planner-data:/data
      - pki-planner:/pki/planner:ro
    # Healthy when it answers a status query through the router (so the router routes, too).
    healthcheck:
      test: ["CMD", "hp-query", "--status", "--connect", "tls/router:7447", "--prefix", "${HP_PREFIX:-hp}", "--timeout-s", "3",
             "--tls-ca", "/pki/planner/ca.pem", "--tls-cert", "/pki/planner/planner.pem",
             "--tls-key", "/pki/planner/planner.key", "--user", "planner", "--password-file", "/pki/planner/planner.password"]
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
    # The key-value store the agents' torchrun meets at (is_host=false: no agent hosts it, so none is special).
    command: ["hp-worker", "rendezvous", "--port", "29400"]
    user: "10004:10004"
    healthcheck:
      test: ["CMD", "python", "-c", "import socket; socket.create_connection(('127.0.0.1', 29400), 2)"]
      interval: 2s
      timeout: 5s
      retries: 30
    stop_signal: SIGTERM
    restart: unless-stopped

  # One service per agent (a `--scale`d replica could not have an identity and volumes of its own); this file's
  # group is agent-0 and agent-1, `python -m launcher.compose --agents N` writes the file for N (see the top).
  # Each agent's identity is its worker id (--worker-id, its certificate's common name and its user name): the
  # router lets it announce, and serve the replay of, that worker id only. Its own user (uid 10100 + i, in the
  # image's hp-agent group, which may write a fresh /runs volume) owns its identity's files; it mounts only its
  # own identity and its own run volume (runs-agent-<i>-of-<N>: a group of another size, which cannot resume
  # this group's checkpoints, gets volumes of its own).
  agent-0:
    <<: *hp-agent
    command:
      - hp-worker
      - torchrun
      - --nnodes=2
      - --nproc-per-node=1
      - --rdzv-backend=c10d
      - --rdzv-endpoint=rendezvous:29400
      - --rdzv-conf=is_host=false
      - --rdzv-id=${HP_GROUP_ID:-hp-2}
      - --max-restarts=${HP_GROUP_RESTARTS:-3}
      - -m
      - agent_worker
      - --worker-id
      - agent-0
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
      - /pki/agent-0/ca.pem
      - --tls-cert
      - /pki/agent-0/agent-0.pem
      - --tls-key
      - /pki/agent-0/agent-0.key
      - --user
      - agent-0
      - --password-file
      - /pki/agent-0/agent-0.password
      - --prefix
      - ${HP_PREFIX:-hp}
      # -1: derived from the worker id, so each agent explores with a seed of its own.
      - --seed
      - "${HP_SEED:--1}"
      - --no-progress
    user: "10100:10002"
    volumes:
      - runs-agent-0-of-2:/runs
      - pki-agent-0:/pki/agent-0:ro

  agent-1:
    <<: *hp-agent
    command:
      - hp-worker
      - torchrun
      - --nnodes=2
      - --nproc-per-node=1
      - --rdzv-backend=c10d
      - --rdzv-endpoint=rendezvous:29400
      - --rdzv-conf=is_host=false
      - --rdzv-id=${HP_GROUP_ID:-hp-2}
      - --max-restarts=${HP_GROUP_RESTARTS:-3}
      - -m
      - agent_worker
      - --worker-id
      - agent-1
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
      - /pki/agent-1/ca.pem
      - --tls-cert
      - /pki/agent-1/agent-1.pem
      - --tls-key
      - /pki/agent-1/agent-1.key
      - --user
      - agent-1
      - --password-file
      - /pki/agent-1/agent-1.password
      - --prefix
      - ${HP_PREFIX:-hp}
      # -1: derived from the worker id, so each agent explores with a seed of its own.
      - --seed
      - "${HP_SEED:--1}"
      - --no-progress
    user: "10101:10002"
    volumes:
      - runs-agent-1-of-2:/runs
      - pki-agent-1:/pki/agent-1:ro

volumes:
  planner-data:
  runs-agent-0-of-2:
  runs-agent-1-of-2:
  # one volume per identity: a service mounts its own only
  pki-ca:
  pki-router:
  pki-planner:
  pki-agent-0:
  pki-agent-1:
  pki-query:
