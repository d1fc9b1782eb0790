# One image for every service of docker-compose.yml: the API, the dispatcher and the Ray nodes.
FROM python:3.11-slim

ENV PIP_NO_CACHE_DIR=1 \
    PYTHONUNBUFFERED=1 \
    SDL_VIDEODRIVER=dummy \
    MUJOCO_GL=egl

# EGL/GL libraries for headless MuJoCo (PointMaze); procps for Ray's process checks
RUN apt-get update \
    && apt-get install -y --no-install-recommends libegl1 libgl1 libglib2.0-0 procps \
    && rm -rf /var/lib/apt/lists/*

WORKDIR /app

# torch first, pinned to the CPU build: anything looser pulls a multi-GB CUDA build
RUN pip install torch==2.13.0 --index-url https://download.pytorch.org/whl/cpu

COPY pyproject.toml README.md ./
COPY higoc ./higoc
COPY service ./service
COPY workers ./workers
COPY migrations ./migrations
COPY examples ./examples
# editable, so the migrations and examples are read from /app as in a checkout; ray[client]
# for the dispatcher's Ray Client connection (RAY_ADDRESS=ray://...)
RUN pip install -e . "ray[client]"

# the one shared volume: database (SQLite default) and artifacts
ENV HIGOC_DATABASE_URL=sqlite:////var/higoc/higoc.db \
    HIGOC_ARTIFACTS=/var/higoc/artifacts

# no service runs as root: the code stays root-owned (read-only to them), the volume is theirs
RUN useradd --create-home --uid 10001 higoc \
    && mkdir -p /var/higoc/artifacts && chown -R higoc:higoc /var/higoc
USER higoc
VOLUME /var/higoc

CMD ["higoc", "--help"]
