# Minimal for now: one service that runs the simulator demo. The distributed training stack
# (router, learner, actors, watchdog, recorder) arrives with the Zenoh and compose issues.
name: moddec
services:
  sim:
    build:
      context: .
      dockerfile: docker/Dockerfile
    image: moddec:latest
    command: ["sim", "--scenario", "${MODDEC_SCENARIO:-all}", "--out", "/data/sim"]
    network_mode: host
    volumes:
      - outputs:/data
volumes:
  outputs:
