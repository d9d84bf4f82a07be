# One image for the planner service and the agent workers; the compose file picks the
# command. Build: docker build -t hindsight-planner:0.1.0 .
FROM python:3.11-slim

# MuJoCo renders offscreen through EGL (only the subgoal figures need it).
RUN apt-get update \
 && apt-get install -y --no-install-recommends libegl1 libgl1 libglib2.0-0 \
 && rm -rf /var/lib/apt/lists/*
ENV PIP_NO_CACHE_DIR=1 MUJOCO_GL=egl PYTHONUNBUFFERED=1

WORKDIR /app
# torch first and pinned, as in the Makefile. For a CPU-only image, point pip at
# PyTorch's CPU wheel index: docker build --build-arg PIP_EXTRA_INDEX_URL=<that index> .
ARG PIP_EXTRA_INDEX_URL=""
RUN pip install torch==2.13.0
COPY pyproject.toml README.md PROTOCOL.md ./
COPY protocol ./protocol
COPY hp_common ./hp_common
COPY planner_service ./planner_service
COPY agent_worker ./agent_worker
COPY launcher ./launcher
RUN pip install .

# Non-root, with the two data volumes writable.
RUN useradd --create-home hp && mkdir -p /data /runs && chown hp /data /runs
USER hp
VOLUME ["/data", "/runs"]
CMD ["hp-planner", "--help"]
