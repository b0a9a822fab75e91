# docker compose up: the official Zenoh router plus every service, on one box.
# Run flags go in TGS_ARGS (the same flags as `make run`), e.g.
#   TGS_ARGS="--task stacking-3 --reward distance" docker compose up --scale actor=4
# Every service takes the same run flags; the run's files land in the `runs` volume.
# Supervision: a service that exits with an error (or, hung, ends itself: see --hang-timeout)
# is restarted by Docker with backoff; exit 0 means the run is over and it stays down. The
# healthcheck asks the bus whether the service holds its liveliness token.
x-service: &service
  build: .
  image: target-stacking:latest
  depends_on: [zenoh]
  environment:
    TGS_CONNECT: tcp/zenoh:7447
  volumes:
    - runs:/app/runs
  stop_signal: SIGINT
  stop_grace_period: 30s
  restart: on-failure

services:
  zenoh:
    image: eclipse/zenoh:1.10.2
    command: ["--listen", "tcp/0.0.0.0:7447", "--no-multicast-scouting"]
    ports:
      - "7447:7447"
      - "8000:8000"

  replay:
    <<: *service
    command: sh -c 'exec python -m replay --run compose --run-dir runs/compose $${TGS_ARGS:-}'
    environment: {TGS_CONNECT: "tcp/zenoh:7447", TGS_ARGS: "${TGS_ARGS:-}"}
    healthcheck:
      test: ["CMD", "python", "-m", "launcher.status", "--run", "compose", "--alive", "replay/0", "--seconds", "5"]
      interval: 30s
      timeout: 20s
      retries: 3
      start_period: 60s

  learner:
    <<: *service
    command: sh -c 'exec python -m learner --run compose --run-dir runs/compose $${TGS_ARGS:-}'
    environment: {TGS_CONNECT: "tcp/zenoh:7447", TGS_ARGS: "${TGS_ARGS:-}"}
    healthcheck:
      test: ["CMD", "python", "-m", "launcher.status", "--run", "compose", "--alive", "learner/0", "--seconds", "5"]
      interval: 30s
      timeout: 20s
      retries: 3
      start_period: 60s

  evaluator:
    <<: *service
    command: sh -c 'exec python -m evaluator --run compose --run-dir runs/compose $${TGS_ARGS:-}'
    environment: {TGS_CONNECT: "tcp/zenoh:7447", TGS_ARGS: "${TGS_ARGS:-}"}
    healthcheck:
      test: ["CMD", "python", "-m", "launcher.status", "--run", "compose", "--alive", "evaluator/0", "--seconds", "5"]
      interval: 30s
      timeout: 20s
      retries: 3
      start_period: 60s

  recorder:
    <<: *service
    command: sh -c 'exec python -m recorder --run compose --run-dir runs/compose $${TGS_ARGS:-}'
    environment: {TGS_CONNECT: "tcp/zenoh:7447", TGS_ARGS: "${TGS_ARGS:-}"}
    healthcheck:
      test: ["CMD", "python", "-m", "launcher.status", "--run", "compose", "--alive", "recorder/0", "--seconds", "5"]
      interval: 30s
      timeout: 20s
      retries: 3
      start_period: 60s

  monitor:
    <<: *service
    command: sh -c 'exec python -m launcher.monitor --run compose --run-dir runs/compose'
    tty: true

  actor:
    <<: *service
    # Each replica names itself after its container; its seed follows the name.
    command: sh -c 'exec python -m actors --run compose --run-dir runs/compose --id "actor-$$HOSTNAME" $${TGS_ARGS:-}'
    environment: {TGS_CONNECT: "tcp/zenoh:7447", TGS_ARGS: "${TGS_ARGS:-}"}
    healthcheck:
      test: ["CMD-SHELL", "python -m launcher.status --run compose --alive actor/actor-$$HOSTNAME --seconds 5"]
      interval: 30s
      timeout: 20s
      retries: 3
      start_period: 60s
    deploy:
      replicas: 2

volumes:
  runs:
