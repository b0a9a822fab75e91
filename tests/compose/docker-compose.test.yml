# The compose test's changes to docker-compose.yml (tests/compose/run.py), for a machine with
# no registry and traffic on loopback only: host networking, services connecting to
# tcp/127.0.0.1:$TGS_PORT (TGS_CONNECT), and the project's own hub in place of the official
# router image, which cannot be pulled here. Everything else is the user's file as it is.
services:
  zenoh:
    image: ${TGS_IMAGE}
    command: ["python", "-m", "launcher.hub", "--listen", "tcp/127.0.0.1:${TGS_PORT}"]
    network_mode: host
  replay: {network_mode: host}
  learner: {network_mode: host}
  evaluator: {network_mode: host}
  recorder: {network_mode: host}
  monitor: {network_mode: host}
  actor: {network_mode: host}
