# One image for every dagcraft service (the command picks the service).
FROM python:3.11-slim
WORKDIR /app
COPY pyproject.toml README.md ./
COPY dagcraft dagcraft
COPY services services
COPY proto proto
COPY finetune finetune
COPY worlds worlds
COPY configs configs
# For a CPU-only image, point pip at a CPU wheel index: --build-arg PIP_EXTRA_INDEX_URL=...
ARG PIP_EXTRA_INDEX_URL=""
RUN pip install --no-cache-dir . \
    && useradd --create-home dagcraft
USER dagcraft
ENTRYPOINT ["dagcraft"]
