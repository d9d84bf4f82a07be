# One image for the planner service and the agent workers; the compose file picks the
# command. Build: docker build -t hindsight-planner:0.1.0 .   (~1.9 GB, CPU torch)
FROM python:3.11-slim

# MuJoCo renders offscreen through EGL (the subgoal figures and the episode videos need it).
RUN apt-get update \
 && apt-get install -y --no-install-recommends libegl1 libgl1 libglib2.0-0 \
 && rm -rf /var/lib/apt/lists/*
ENV PIP_NO_CACHE_DIR=1 MUJOCO_GL=egl PYTHONUNBUFFERED=1

WORKDIR /app
# torch first and pinned, from PyTorch's CPU wheel index by default: the plain PyPI wheel is the
# CUDA build (a 5.9 GB image). A mirror: --build-arg PIP_EXTRA_INDEX_URL=<its CPU index>.
ARG PIP_EXTRA_INDEX_URL=https://download.pytorch.org/whl/cpu
RUN pip install torch==2.13.0
# The dependencies in a layer of their own (read from pyproject.toml), so a change of our code
# rebuilds only the last layers.
COPY pyproject.toml ./
RUN python -c "import tomllib; print('\n'.join(tomllib.load(open('pyproject.toml', 'rb'))['project']['dependencies']))" \
      > /tmp/requirements.txt \
 && pip install -r /tmp/requirements.txt && rm /tmp/requirements.txt
COPY README.md PROTOCOL.md ./
COPY protocol ./protocol
COPY hp_common ./hp_common
COPY planner_service ./planner_service
COPY agent_worker ./agent_worker
COPY launcher ./launcher
COPY presets ./presets
COPY hindsight_planner ./hindsight_planner
RUN pip install --no-deps . && hp-worker --help > /dev/null && hp-planner --help > /dev/null

# Non-root. Compose runs each service as a user of its own (docker-compose.yml): the planner (10001) owns /data;
# /runs belongs to the hp-agent group (10002), which every agent's user (10100 + i) is in, so a fresh run volume
# there is writable by the one agent that mounts it; /pki holds one directory per identity, each made and owned
# by the pki service.
RUN useradd --create-home hp \
 && useradd --uid 10001 --create-home hp-planner && useradd --uid 10002 --create-home hp-agent \
 && useradd --uid 10004 --create-home hp-rendezvous \
 && mkdir -p /data /runs /pki && chown hp-planner /data && chown hp-agent:hp-agent /runs \
 && chmod 700 /data && chmod 770 /runs
USER hp
VOLUME ["/data", "/runs"]
CMD ["hp-planner", "--help"]
