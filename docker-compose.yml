# The deployment grows service by service; today it runs the in-process trainer.
# The services issue replaces this with zenohd, sim, learner, commander, monitor, prometheus,
# grafana (and ollama under the `llm` profile).
services:
  trainer:
    build: .
    image: dagcraft:latest
    command: ["train", "--config", "configs/hrl_oracle.yaml", "--no-progress"]
    volumes:
      - ./runs:/app/runs
