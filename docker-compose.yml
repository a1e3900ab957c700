# The dagcraft services over one Zenoh router, on a private bridge network.
#
#   export DAGCRAFT_TOKEN=$(openssl rand -base64 24)   # required, see below
#   docker compose up --build        # zenohd, monitor, commander, learner, sim, prometheus, grafana
#   docker compose --profile llm up  # ... and ollama (+ ollama-pull), for an LLM commander:
#                                    #     DAGCRAFT_CONFIG=configs/hrl_ollama.yaml
#   DAGCRAFT_SIM_WORKERS=2 docker compose --profile two-sims up    # two sim containers
#
# No registry here? `make image` builds dagcraft:latest offline (README, "Run with Docker");
# docker-compose.local.yml swaps the images that cannot be had for local ones.
#
# Every dagcraft service is the same image (Dockerfile); its `command:` picks the service. They
# all connect to the router as `tcp/zenohd:7447` inside the `dagcraft` network. Host ports are
# published on 127.0.0.1 only (zenohd 7447, the monitor's dashboard 9180, prometheus 9090,
# grafana 3000, ollama 11434). Inside the network the services serve /metrics on 0.0.0.0
# (`--metrics-host`) so Prometheus can scrape them; those ports are not published.
#
# Order: the router, then the monitor (healthy = its recorder is subscribed: `dagcraft health`
# reads the heartbeat file each service writes), then the others, so the recording holds every
# message. A service that crashes is restarted (restart: on-failure) and rejoins the run; one
# that finishes (the learner at the end of its budget sends STOP) exits 0 and stays down. The
# monitor stays up after the run (it ignores a run-wide STOP) until `docker compose down`,
# which closes its recording cleanly.
#
# Files: the learner and the monitor write to ./runs/compose (checkpoint, stats, recordings).
# `runs-init` (root, once) creates that folder and gives it to the services' uid
# (DAGCRAFT_UID, default 1000, the image's), so a fresh clone needs no mkdir/chown by hand.
#
# The router config is generated: python scripts/gen_zenoh_configs.py (--check in the tests).
#
# DAGCRAFT_TOKEN is required (no default: a default would be a secret everyone knows): every
# dagcraft service gets it from your environment, and only a Control carrying it is obeyed.
# (compose reads ./.env; keep that file out of git). Without it compose refuses to start and
# says "set DAGCRAFT_TOKEN".

x-dagcraft-env: &dagcraft-env
  DAGCRAFT_TOKEN: ${DAGCRAFT_TOKEN:?set DAGCRAFT_TOKEN (see the top of docker-compose.yml)}
  DAGCRAFT_HEALTH_DIR: /tmp/dagcraft-health

networks:
  dagcraft:
    driver: bridge

volumes:
  prometheus-data:
  grafana-data:
  ollama-models:

services:
  zenohd:
    image: eclipse/zenoh:1.10.2  # the Python package's version (eclipse-zenoh==1.10.2)
    command: ["-c", "/etc/zenoh/router.json5"]
    volumes:
      - ./deploy/zenoh/router.json5:/etc/zenoh/router.json5:ro
    # router.json5 listens on tcp/0.0.0.0:7447 inside the network; on the host, loopback only
    ports:
      - "127.0.0.1:7447:7447"
    networks: [dagcraft]
    restart: unless-stopped

  runs-init:
    image: dagcraft:latest
    build: .
    user: root
    environment:
      DAGCRAFT_UID: ${DAGCRAFT_UID:-1000}
    command: ["sh", "-c", "mkdir -p /app/runs/compose && chown \"$$DAGCRAFT_UID\" /app/runs/compose"]
    volumes:
      - ./runs:/app/runs
    network_mode: none

  monitor:
    image: dagcraft:latest
    environment: *dagcraft-env
    command: ["python", "-m", "dagcraft.services.monitor.service",
              "--connect", "tcp/zenohd:7447", "--run-id", "compose",
              "--config", "${DAGCRAFT_CONFIG:-configs/hrl_oracle.yaml}",
              "--run-dir", "/app/runs/compose", "--sim-workers", "${DAGCRAFT_SIM_WORKERS:-1}",
              "--metrics-host", "0.0.0.0", "--dashboard-port", "9180"]
    volumes:
      - ./runs:/app/runs
    ports:
      - "127.0.0.1:9180:9180"  # the dashboard
    healthcheck:
      test: ["CMD", "dagcraft", "health", "--service", "monitor"]
      interval: 5s
      timeout: 5s
      retries: 3
      start_period: 60s
    depends_on:
      zenohd:
        condition: service_started
      runs-init:
        condition: service_completed_successfully
    networks: [dagcraft]
    restart: on-failure

  commander:
    image: dagcraft:latest
    environment: *dagcraft-env
    command: ["python", "-m", "dagcraft.services.commander.service",
              "--connect", "tcp/zenohd:7447", "--run-id", "compose",
              "--config", "${DAGCRAFT_CONFIG:-configs/hrl_oracle.yaml}",
              "--run-dir", "/app/runs/compose", "--sim-workers", "${DAGCRAFT_SIM_WORKERS:-1}",
              "--metrics-host", "0.0.0.0"]
    healthcheck:
      test: ["CMD", "dagcraft", "health", "--service", "commander"]
      interval: 5s
      timeout: 5s
      retries: 3
      start_period: 120s
    depends_on:
      monitor:
        condition: service_healthy
    networks: [dagcraft]
    restart: on-failure

  learner:
    image: dagcraft:latest
    environment: *dagcraft-env
    command: ["python", "-m", "dagcraft.services.learner.service",
              "--connect", "tcp/zenohd:7447", "--run-id", "compose",
              "--config", "${DAGCRAFT_CONFIG:-configs/hrl_oracle.yaml}",
              "--run-dir", "/app/runs/compose", "--sim-workers", "${DAGCRAFT_SIM_WORKERS:-1}",
              "--metrics-host", "0.0.0.0"]
    volumes:
      - ./runs:/app/runs
    healthcheck:
      test: ["CMD", "dagcraft", "health", "--service", "learner"]
      interval: 5s
      timeout: 5s
      retries: 3
      start_period: 60s
    depends_on:
      monitor:
        condition: service_healthy
    networks: [dagcraft]
    restart: on-failure

  sim:
    image: dagcraft:latest
    environment: *dagcraft-env
    command: ["python", "-m", "dagcraft.services.sim.service",
              "--connect", "tcp/zenohd:7447", "--run-id", "compose",
              "--config", "${DAGCRAFT_CONFIG:-configs/hrl_oracle.yaml}",
              "--run-dir", "/app/runs/compose", "--sim-workers", "${DAGCRAFT_SIM_WORKERS:-1}",
              "--worker", "0", "--metrics-host", "0.0.0.0"]
    healthcheck:
      test: ["CMD", "dagcraft", "health", "--service", "sim-0"]
      interval: 5s
      timeout: 5s
      retries: 3
      start_period: 60s
    depends_on:
      monitor:
        condition: service_healthy
    networks: [dagcraft]
    restart: on-failure

  # The second sim worker, with DAGCRAFT_SIM_WORKERS=2 (every service then expects two shards).
  # (`--scale sim=2` does not work: each worker needs its own --worker index.)
  sim-1:
    image: dagcraft:latest
    profiles: ["two-sims"]
    environment: *dagcraft-env
    command: ["python", "-m", "dagcraft.services.sim.service",
              "--connect", "tcp/zenohd:7447", "--run-id", "compose",
              "--config", "${DAGCRAFT_CONFIG:-configs/hrl_oracle.yaml}",
              "--run-dir", "/app/runs/compose", "--sim-workers", "${DAGCRAFT_SIM_WORKERS:-2}",
              "--worker", "1", "--metrics-host", "0.0.0.0"]
    healthcheck:
      test: ["CMD", "dagcraft", "health", "--service", "sim-1"]
      interval: 5s
      timeout: 5s
      retries: 3
      start_period: 60s
    depends_on:
      monitor:
        condition: service_healthy
    networks: [dagcraft]
    restart: on-failure

  # Scrapes the services' /metrics endpoints (prometheus/prometheus.yml).
  prometheus:
    image: prom/prometheus:v3.4.1
    volumes:
      - ./prometheus/prometheus.yml:/etc/prometheus/prometheus.yml:ro
      - prometheus-data:/prometheus
    ports:
      - "127.0.0.1:9090:9090"
    networks: [dagcraft]
    restart: unless-stopped

  grafana:
    image: grafana/grafana:12.0.2
    volumes:
      - ./grafana/provisioning:/etc/grafana/provisioning:ro
      - ./grafana/dashboards:/etc/dagcraft/grafana-dashboards:ro
      - grafana-data:/var/lib/grafana
    ports:
      - "127.0.0.1:3000:3000"
    depends_on: [prometheus]
    networks: [dagcraft]
    restart: unless-stopped

  # A local LLM for the commander; only with `--profile llm` (and DAGCRAFT_CONFIG pointing at
  # a config whose commander is `backend: ollama, host: http://ollama:11434`, e.g.
  # configs/hrl_ollama.yaml). Until the model is pulled, the commander's queries fail fast and
  # its fallback answers; the run trains on.
  ollama:
    image: ollama/ollama:0.9.6
    profiles: ["llm"]
    volumes:
      - ollama-models:/root/.ollama
    ports:
      - "127.0.0.1:11434:11434"
    networks: [dagcraft]
    restart: unless-stopped

  # Pulls the model once into the ollama-models volume (needs the Ollama registry; a machine
  # without one: copy a model into the volume, or `docker compose exec ollama ollama create`).
  ollama-pull:
    image: ollama/ollama:0.9.6
    profiles: ["llm"]
    entrypoint: ["ollama", "pull", "${DAGCRAFT_OLLAMA_MODEL:-qwen2.5:7b}"]
    environment:
      OLLAMA_HOST: ollama:11434
    depends_on: [ollama]
    networks: [dagcraft]
    restart: "no"
