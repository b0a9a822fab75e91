# docker compose up: the official Zenoh router plus every service, on one box.
# Run flags go in TGS_ARGS (the same flags as `make run`), e.g.
#   TGS_ARGS="--task stacking-3 --reward distance" docker compose up --scale actor=4
# Every service takes the same run flags; the run's files land in the `runs` volume.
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

  learner:
    <<: *service
    command: sh -c 'exec python -m learner --run compose --run-dir runs/compose $${TGS_ARGS:-}'
    environment: {TGS_CONNECT: "tcp/zenoh:7447", TGS_ARGS: "${TGS_ARGS:-}"}

  evaluator:
    <<: *service
    command: sh -c 'exec python -m evaluator --run compose --run-dir runs/compose $${TGS_ARGS:-}'
    environment: {TGS_CONNECT: "tcp/zenoh:7447", TGS_ARGS: "${TGS_ARGS:-}"}

  recorder:
    <<: *service
    command: sh -c 'exec python -m recorder --run compose --run-dir runs/compose $${TGS_ARGS:-}'
    environment: {TGS_CONNECT: "tcp/zenoh:7447", TGS_ARGS: "${TGS_ARGS:-}"}

  monitor:
    <<: *service
    command: sh -c 'exec python -m launcher.monitor --run compose --run-dir runs/compose'
    tty: true

  actor:
    <<: *service
    # Each replica names itself after its container; its seed follows the name.
    command: sh -c 'exec python -m actors --run compose --run-dir runs/compose --id "actor-$$HOSTNAME" $${TGS_ARGS:-}'
    environment: {TGS_CONNECT: "tcp/zenoh:7447", TGS_ARGS: "${TGS_ARGS:-}"}
    deploy:
      replicas: 2

volumes:
  runs:
