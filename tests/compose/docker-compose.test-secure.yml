# With docker-compose.secure.yml in the compose test: the project's hub takes the router's
# secure config in place of the official router, on loopback (host networking).
services:
  zenoh:
    command: ["python", "-m", "launcher.hub", "--zenoh-config", "/secrets/router.json5", "--listen", "tls/127.0.0.1:${TGS_PORT}"]
  actor-0: {network_mode: host}
  actor-1: {network_mode: host}
