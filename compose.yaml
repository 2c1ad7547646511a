# moddec's distributed training: router, learner, N actors, watchdog and recorder, one image.
#
#   docker compose up -d                      # build on first use, start with MODDEC_ACTORS actors (default 2)
#   docker compose up -d --scale actor=4      # more actors
#   docker compose logs -f learner            # progress
#   docker compose down                       # stop: checkpoints and MCAP recordings are finished first
#
# Settings come from the environment or .env (documented defaults in .env.example). Every service
# uses the host's network, so all traffic stays on 127.0.0.1 unless MODDEC_LISTEN says otherwise.
# Each service reads its settings as environment variables, the MODDEC_* names of its command's
# options (`moddec learner --help` lists them); the defaults here are the configs' own
# (tests/test_defaults.py compares them), so every service gets every setting.
name: moddec

x-settings: &settings
  MODDEC_RUN: ${MODDEC_RUN:-default}
  MODDEC_SCENARIO: ${MODDEC_SCENARIO:-single_lane_following}
  MODDEC_ALGO: ${MODDEC_ALGO:-lbm}
  MODDEC_STEPS: ${MODDEC_STEPS:-20480}
  MODDEC_SEED: ${MODDEC_SEED:-0}
  MODDEC_WINDOW: ${MODDEC_WINDOW:-1}
  MODDEC_HOLD: ${MODDEC_HOLD:-1}
  MODDEC_COMMIT: ${MODDEC_COMMIT:-20}
  MODDEC_DEMO_KEEP: ${MODDEC_DEMO_KEEP:-30}
  MODDEC_DATASET: ${MODDEC_DATASET:-}          # empty: collect expert demonstrations on first use
  MODDEC_ACTORS: ${MODDEC_ACTORS:-2}             # the actor replicas (the Docker watchdog finds them itself)
  MODDEC_CHUNK_STEPS: ${MODDEC_CHUNK_STEPS:-128}
  MODDEC_HANG_TIMEOUT: ${MODDEC_HANG_TIMEOUT:-30}
  MODDEC_ROUTER: ${MODDEC_ROUTER:-tcp/127.0.0.1:7447}
  MODDEC_LISTEN: ${MODDEC_LISTEN:-tcp/127.0.0.1:7447}
  MODDEC_CONNECT_TIMEOUT: ${MODDEC_CONNECT_TIMEOUT:-60}
  MODDEC_LOG_DIR: /data/logs

x-moddec: &moddec
  image: ${MODDEC_IMAGE:-moddec:latest}
  network_mode: host
  init: true              # a small init as PID 1 forwards signals (and reaps), so SIGTERM always arrives
  environment: *settings
  volumes:
    - logs:/data/logs

services:
  router:
    <<: *moddec
    build:
      context: .
      dockerfile: docker/Dockerfile
      network: host
      args:
        BASE_IMAGE: ${MODDEC_BASE_IMAGE:-python:3.11-slim-bookworm}
    command: ["router"]
    healthcheck:
      test: ["CMD", "moddec", "status", "router"]
      interval: 5s
      timeout: 5s
      retries: 12
    restart: unless-stopped

  learner:
    <<: *moddec
    command: ["learner", "--out", "/data/checkpoints/${MODDEC_RUN:-default}"]
    environment:
      <<: *settings
      MODDEC_DEMOS_DIR: /data/datasets/expert
    volumes:
      - datasets:/data/datasets
      - checkpoints:/data/checkpoints
      - logs:/data/logs
    depends_on:
      router: {condition: service_healthy}
    healthcheck:
      test: ["CMD", "moddec", "status", "learner"]
      interval: 10s
      timeout: 8s
      retries: 6            # it answers from its start, while it collects demonstrations too
      start_period: 30s
    stop_grace_period: 60s  # SIGTERM: finish the update in hand, write the checkpoint
    restart: on-failure:5   # a configuration error stops after 5 tries, its message in the log

  actor:
    <<: *moddec
    command: ["actor"]
    deploy:
      replicas: ${MODDEC_ACTORS:-2}
    depends_on:
      router: {condition: service_healthy}
    healthcheck:
      test: ["CMD", "moddec", "status", "actor"]
      interval: 10s
      timeout: 5s
      retries: 6
      start_period: 20s
    stop_grace_period: 30s  # SIGTERM: finish and publish the chunk in hand
    restart: on-failure:5   # exits are compose's to restart; hangs are the watchdog's

  watchdog:
    <<: *moddec
    user: "0:0"             # the Docker socket belongs to root
    command: ["watchdog", "--backend", "docker"]
    environment:
      <<: *settings
      MODDEC_COMPOSE_PROJECT: ${COMPOSE_PROJECT_NAME:-moddec}
    volumes:
      - /var/run/docker.sock:/var/run/docker.sock
      - logs:/data/logs
    depends_on:
      router: {condition: service_healthy}
    healthcheck:
      test: ["CMD", "moddec", "status", "watchdog"]
      interval: 10s
      timeout: 5s
      retries: 6
      start_period: 20s
    restart: on-failure:5

  recorder:
    <<: *moddec
    command: ["recorder", "--out", "/data/recordings/${MODDEC_RUN:-default}"]
    volumes:
      - recordings:/data/recordings
      - logs:/data/logs
    depends_on:
      router: {condition: service_healthy}
    stop_grace_period: 30s  # SIGTERM: finish the open MCAP file
    restart: on-failure:5

volumes:
  datasets:
  checkpoints:
  recordings:
  logs:
