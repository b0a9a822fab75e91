# The official Zenoh router plus every service, one box:
#
#   mkdir -p runs && docker compose up --build --abort-on-container-exit --exit-code-from monitor
#
# The run's files land in ./runs/$TGS_RUN (default runs/compose; `make view RUN=runs/compose`).
# Run flags, the same as `make run`'s, go in TGS_ARGS; more actors with --scale:
#   TGS_ARGS="--task stacking-3 --reward distance" docker compose up ... --scale actor=4
# A second `up` with the same TGS_RUN continues that run (checkpoint, replay snapshot, test
# epochs); once its final test epoch is in, `up` says so and returns 0. A new run: a new TGS_RUN.
#
# Supervision fits --abort-on-container-exit: each container keeps its one service
# (python -m launcher.keep), restarting it inside the container with backoff when it fails or
# hangs (the service's watchdog exits 70). A container exits only when its service is done
# (0: the run is over) or has given up (1): either way the whole stack stops, and the monitor's
# exit code, which `up` returns, says which (0 only once the final test epoch is in). The
# healthcheck asks the bus whether the service holds its liveliness token. Ctrl-C or
# `docker compose down`: every service gets SIGINT and stops cleanly (the learner saves a
# checkpoint, replay a snapshot). The router's port is published on 127.0.0.1 only
# (docker-compose.override.yml): set TGS_BIND=0.0.0.0 to let actors on other machines join,
# and then use the secure variant (docker-compose.secure.yml).
x-service: &service
  build:
    context: .
    args:
      BASE: ${TGS_BASE_IMAGE:-python:3.11-slim}
      TORCH_INDEX: ${TGS_TORCH_INDEX:-https://download.pytorch.org/whl/cpu}  # a CUDA build: docker-compose.gpu.yml
  image: ${TGS_IMAGE:-target-stacking:latest}
  depends_on: [zenoh]
  volumes:
    - ${TGS_RUNS:-./runs}:/app/runs
  stop_signal: SIGINT
  stop_grace_period: 40s
  restart: "no"

x-environment: &environment
  TGS_CONNECT: ${TGS_CONNECT:-tcp/zenoh:7447}
  TGS_RUN: ${TGS_RUN:-compose}
  TGS_ARGS: ${TGS_ARGS:-}

x-healthcheck: &healthcheck
  test: ["CMD-SHELL", "python -m launcher.status --run \"$$TGS_RUN\" --alive \"$$TGS_ALIVE\" --seconds 5"]
  interval: 30s
  timeout: 20s
  retries: 3
  start_period: 60s

services:
  zenoh:
    image: eclipse/zenoh:1.10.2
    # No REST API: it would let anyone who reaches it read and write the bus. No shared-memory
    # transport and room for 4,096 handshakes at once (5 s each), as the project's own hub has:
    # under Zenoh's defaults ~350 idle sessions, or 200 stalled connections, locked newcomers out.
    command: ["--listen", "tcp/0.0.0.0:7447", "--no-multicast-scouting", "--rest-http-port", "none",
              "--cfg=transport/shared_memory/enabled:false", "--cfg=transport/unicast/accept_pending:4096",
              "--cfg=transport/unicast/accept_timeout:5000"]
    # Its port is published in docker-compose.override.yml (read by a plain `docker compose up`).

  replay:
    <<: *service
    command: sh -c 'exec python -m launcher.keep -- replay --run "$$TGS_RUN" --run-dir "runs/$$TGS_RUN" $$TGS_ARGS'
    environment: {<<: *environment, TGS_ALIVE: replay/0}
    healthcheck: *healthcheck

  learner:
    <<: *service
    command: sh -c 'exec python -m launcher.keep -- learner --run "$$TGS_RUN" --run-dir "runs/$$TGS_RUN" $$TGS_ARGS'
    environment: {<<: *environment, TGS_ALIVE: learner/0}
    healthcheck: *healthcheck

  evaluator:
    <<: *service
    command: sh -c 'exec python -m launcher.keep -- evaluator --run "$$TGS_RUN" --run-dir "runs/$$TGS_RUN" $$TGS_ARGS'
    environment: {<<: *environment, TGS_ALIVE: evaluator/0}
    healthcheck: *healthcheck

  recorder:
    <<: *service
    command: sh -c 'exec python -m launcher.keep -- recorder --run "$$TGS_RUN" --run-dir "runs/$$TGS_RUN" $$TGS_ARGS'
    environment: {<<: *environment, TGS_ALIVE: recorder/0}
    healthcheck: *healthcheck

  # The progress bar, the run's curves (training.rrd), and the stack's exit code.
  monitor:
    <<: *service
    command: sh -c 'exec python -m launcher.monitor --run "$$TGS_RUN" --run-dir "runs/$$TGS_RUN"'
    environment: *environment
    tty: true

  actor:
    <<: *service
    # Each replica is actor-<its container id>; its seed and exploration follow the id. With
    # --stay an actor that has spent the budget waits for the run's end instead of exiting.
    command: sh -c 'exec python -m launcher.keep -- actors --run "$$TGS_RUN" --run-dir "runs/$$TGS_RUN" --id container --stay $$TGS_ARGS'
    environment: {<<: *environment, TGS_ALIVE: actor/container}
    healthcheck: *healthcheck
    deploy:
      replicas: 2
