# One image for every dagcraft service; docker-compose.yml's `command:` picks the service
# (`python -m dagcraft.services.<name>.service ...`). No ENTRYPOINT, so any command works:
#   docker run --rm dagcraft:latest dagcraft --help
FROM python:3.11-slim

# For a CPU-only image, point pip at a CPU wheel index: --build-arg PIP_EXTRA_INDEX_URL=...
# (pip reads the build arg from the environment of the RUN below.)
ARG PIP_EXTRA_INDEX_URL=""
# The uid that owns what the services write; match it to the owner of the host's ./runs
# (mounted at /app/runs by docker-compose.yml): --build-arg DAGCRAFT_UID=$(id -u)
ARG DAGCRAFT_UID=1000

ENV PYTHONUNBUFFERED=1 \
    PYTHONDONTWRITEBYTECODE=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1

# Build from /src, not /app: the folders map to dagcraft.* import names only once installed
# (services/ -> dagcraft.services), and a source dagcraft/ in the working directory would
# shadow the installed package for `python -m`.
WORKDIR /src
COPY pyproject.toml README.md ./
COPY dagcraft dagcraft
COPY services services
COPY proto proto
COPY finetune finetune
COPY worlds worlds
COPY configs configs
RUN pip install --no-cache-dir . \
    && rm -rf /src

# The services run from /app: configs/ for --config, runs/ for --run-dir.
WORKDIR /app
COPY configs configs
RUN useradd --create-home --uid "${DAGCRAFT_UID}" dagcraft \
    && mkdir -p /app/runs \
    && chown dagcraft /app/runs
USER dagcraft
CMD ["dagcraft", "--help"]
