# The dagcraft services over one Zenoh router, on a private bridge network.
#
#   docker compose up --build          # zenohd, monitor, commander, learner, sim, prometheus, grafana
#   docker compose --profile llm up    # ... and ollama, for an LLM commander
#
# Every service is the same image (Dockerfile); its `command:` picks the service. They all
# connect to the router as `tcp/zenohd:7447` inside the `dagcraft` network. Host ports are
# published on 127.0.0.1 only (zenohd 7447, the monitor's dashboard 9180, prometheus 9090,
# grafana 3000, ollama 11434). Inside the network the services serve /metrics on 0.0.0.0
# (`--metrics-host`) so Prometheus can scrape them; those ports are not published.
# The learner and the monitor write to ./runs/compose (checkpoints, stats, recordings); ./runs
# must be writable by the image's uid (build with --build-arg DAGCRAFT_UID=$(id -u)).
#
# The router config is generated: python scripts/gen_zenoh_configs.py (--check in the tests).
#
# DAGCRAFT_TOKEN is required (no default: a default would be a secret everyone knows): every
# dagcraft service gets it from your environment, and only a Control carrying it is obeyed.
#   export DAGCRAFT_TOKEN=$(openssl rand -base64 24)   # or DAGCRAFT_TOKEN=... in ./.env
# (compose reads ./.env; keep that file out of git). Without it `docker compose` refuses to
# start and says "set DAGCRAFT_TOKEN".

x-dagcraft-env: &dagcraft-env
  DAGCRAFT_TOKEN: ${DAGCRAFT_TOKEN:?set DAGCRAFT_TOKEN (see the top of docker-compose.yml)}

networks:
  dagcraft:
    driver: bridge

volumes:
  prometheus-data:
  grafana-data:
  ollama-models:

services:
  zenohd:
    image: eclipse/zenoh:1.10.2
    command: ["-c", "/etc/zenoh/router.json5"]
    volumes:
      - ./deploy/zenoh/router.json5:/etc/zenoh/router.json5:ro
    # router.json5 listens on tcp/0.0.0.0:7447 inside the network; on the host, loopback only
    ports:
      - "127.0.0.1:7447:7447"
    networks: [dagcraft]
    restart: unless-stopped

  # The monitor starts first (after the router), so its recording holds every message.
  monitor:
    build: .
    image: dagcraft:latest
    environment: *dagcraft-env
    command: ["python", "-m", "dagcraft.services.monitor.service",
              "--connect", "tcp/zenohd:7447", "--run-id", "compose",
              "--config", "configs/hrl_oracle.yaml", "--run-dir", "/app/runs/compose",
              "--sim-workers", "1", "--metrics-host", "0.0.0.0", "--dashboard-port", "9180"]
    volumes:
      - ./runs:/app/runs
    ports:
      - "127.0.0.1:9180:9180"  # the dashboard
    depends_on:
      zenohd:
        condition: service_started
    networks: [dagcraft]

  commander:
    build: .
    image: dagcraft:latest
    environment: *dagcraft-env
    command: ["python", "-m", "dagcraft.services.commander.service",
              "--connect", "tcp/zenohd:7447", "--run-id", "compose",
              "--config", "configs/hrl_oracle.yaml", "--run-dir", "/app/runs/compose",
              "--sim-workers", "1", "--metrics-host", "0.0.0.0"]
    depends_on:
      zenohd:
        condition: service_started
      monitor:
        condition: service_started
    networks: [dagcraft]

  learner:
    build: .
    image: dagcraft:latest
    environment: *dagcraft-env
    command: ["python", "-m", "dagcraft.services.learner.service",
              "--connect", "tcp/zenohd:7447", "--run-id", "compose",
              "--config", "configs/hrl_oracle.yaml", "--run-dir", "/app/runs/compose",
              "--sim-workers", "1", "--metrics-host", "0.0.0.0"]
    volumes:
      - ./runs:/app/runs
    depends_on:
      zenohd:
        condition: service_started
      monitor:
        condition: service_started
    networks: [dagcraft]

  # One sim worker. For two: set "--sim-workers", "2" in every dagcraft service's command
  # (the learner waits for all shards) and add a second worker next to this one:
  #
  #   sim-1:
  #     image: dagcraft:latest
  #     command: ["python", "-m", "dagcraft.services.sim.service",
  #               "--connect", "tcp/zenohd:7447", "--run-id", "compose",
  #               "--config", "configs/hrl_oracle.yaml", "--run-dir", "/app/runs/compose",
  #               "--worker", "1", "--sim-workers", "2", "--metrics-host", "0.0.0.0"]
  #     depends_on: {zenohd: {condition: service_started}, monitor: {condition: service_started}}
  #     networks: [dagcraft]
  #
  # (`--scale sim=2` does not work: each worker needs its own --worker index.)
  sim:
    build: .
    image: dagcraft:latest
    environment: *dagcraft-env
    command: ["python", "-m", "dagcraft.services.sim.service",
              "--connect", "tcp/zenohd:7447", "--run-id", "compose",
              "--config", "configs/hrl_oracle.yaml", "--run-dir", "/app/runs/compose",
              "--worker", "0", "--sim-workers", "1", "--metrics-host", "0.0.0.0"]
    depends_on:
      zenohd:
        condition: service_started
      monitor:
        condition: service_started
    networks: [dagcraft]

  # Scrapes the services' /metrics endpoints (prometheus/prometheus.yml).
  prometheus:
    image: prom/prometheus
    volumes:
      - ./prometheus/prometheus.yml:/etc/prometheus/prometheus.yml:ro
      - prometheus-data:/prometheus
    ports:
      - "127.0.0.1:9090:9090"
    networks: [dagcraft]
    restart: unless-stopped

  grafana:
    image: grafana/grafana
    volumes:
      - ./grafana/provisioning:/etc/grafana/provisioning:ro
      - ./grafana/dashboards:/etc/dagcraft/grafana-dashboards:ro
      - grafana-data:/var/lib/grafana
    ports:
      - "127.0.0.1:3000:3000"
    depends_on: [prometheus]
    networks: [dagcraft]
    restart: unless-stopped

  # A local LLM for the commander; only with `--profile llm`.
  ollama:
    image: ollama/ollama
    profiles: ["llm"]
    volumes:
      - ollama-models:/root/.ollama
    ports:
      - "127.0.0.1:11434:11434"
    networks: [dagcraft]
    restart: unless-stopped
