# The secure variant of docker-compose.yml: TLS only, a password per role, and access control
# that lets each role do only its own part (docs/SECURITY.md). Once, make the secrets:
#   docker compose build && make compose-secrets   # -> ./secrets (owner-only, for the image's user tgs)
# then:
#   docker compose -f docker-compose.yml -f docker-compose.override.yml -f docker-compose.secure.yml \
#     up --build --abort-on-container-exit --exit-code-from monitor
# The router takes secrets/router.json5 (TLS on 7447, no REST API); each service mounts only its
# own role's config (which holds the CA), never the router's key or the other roles' passwords.
services:
  zenoh:
    command: ["-c", "/secrets/router.json5"]
    volumes:
      - ${TGS_SECRETS:-./secrets}:/secrets:ro

  replay:
    environment: {TGS_CONNECT: "${TGS_SECURE_CONNECT:-tls/zenoh:7447}", TGS_ZENOH_CONFIG: /secrets/replay.json5}
    volumes: ["${TGS_SECRETS:-./secrets}/replay.json5:/secrets/replay.json5:ro"]

  learner:
    environment: {TGS_CONNECT: "${TGS_SECURE_CONNECT:-tls/zenoh:7447}", TGS_ZENOH_CONFIG: /secrets/learner.json5}
    volumes: ["${TGS_SECRETS:-./secrets}/learner.json5:/secrets/learner.json5:ro"]

  evaluator:
    environment: {TGS_CONNECT: "${TGS_SECURE_CONNECT:-tls/zenoh:7447}", TGS_ZENOH_CONFIG: /secrets/evaluator.json5}
    volumes: ["${TGS_SECRETS:-./secrets}/evaluator.json5:/secrets/evaluator.json5:ro"]

  recorder:
    environment: {TGS_CONNECT: "${TGS_SECURE_CONNECT:-tls/zenoh:7447}", TGS_ZENOH_CONFIG: /secrets/recorder.json5}
    volumes: ["${TGS_SECRETS:-./secrets}/recorder.json5:/secrets/recorder.json5:ro"]

  monitor:  # the operator's identity: it watches the whole run
    environment: {TGS_CONNECT: "${TGS_SECURE_CONNECT:-tls/zenoh:7447}", TGS_ZENOH_CONFIG: /secrets/launcher.json5}
    volumes: ["${TGS_SECRETS:-./secrets}/launcher.json5:/secrets/launcher.json5:ro"]

  actor:
    environment: {TGS_CONNECT: "${TGS_SECURE_CONNECT:-tls/zenoh:7447}", TGS_ZENOH_CONFIG: /secrets/actor.json5}
    volumes: ["${TGS_SECRETS:-./secrets}/actor.json5:/secrets/actor.json5:ro"]
