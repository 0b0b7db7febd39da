# One image for every TREND role; the role is the command (trend learner | labeller | actor | router).
#   docker build -f docker/Dockerfile -t trend .                                   # CPU torch (default)
#   docker build -f docker/Dockerfile --build-arg TORCH_INDEX=https://download.pytorch.org/whl/cu124 -t trend:cuda .
FROM python:3.11-slim-bookworm

ARG TORCH_SPEC="torch==2.13.0"
ARG TORCH_INDEX="https://download.pytorch.org/whl/cpu"

# EGL (Mesa llvmpipe) and OSMesa for offscreen MuJoCo rendering; tini reaps children and forwards signals.
# gcc/g++: the compiled parts built on first use for the host's CPU (the actor's policy kernel and
# segment writer, actor.policy_kernel / actor.segment_write; the learner's segment check,
# learner.segment_check) and torch.compile's CPU code (reward.compile); without them each falls back,
# slower, with a warning.
RUN apt-get update \
 && apt-get install -y --no-install-recommends libegl1 libegl-mesa0 libgl1-mesa-dri libosmesa6 tini \
    gcc g++ libc6-dev \
 && rm -rf /var/lib/apt/lists/*

ENV PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    MUJOCO_GL=egl \
    TREND_BUS__MODE=client

WORKDIR /app
# torch first, from the chosen index (CPU by default), so the project's open torch range is satisfied.
RUN pip install --index-url "${TORCH_INDEX}" "${TORCH_SPEC}"
COPY pyproject.toml README.md ./
COPY trend_core ./trend_core
COPY services ./services
COPY configs ./configs
RUN pip install .

RUN useradd --create-home --uid 1000 trend && mkdir -p /runs && chown 1000:1000 /runs
USER 1000
VOLUME ["/runs"]

# Each role answers `trend health` (TREND_ROLE, set by compose.yaml): learner, labeller and actors
# are healthy when their own liveliness token is visible on the bus, i.e. they reached the router.
HEALTHCHECK --interval=15s --timeout=10s --start-period=60s --retries=3 CMD ["trend", "health"]

ENTRYPOINT ["tini", "--"]
CMD ["trend", "--help"]
