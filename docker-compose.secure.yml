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

  # Each actor has an identity of its own (user actor-K, allowed to publish only under its own
  # id), so actors here are services, not replicas of one: compose gives every replica the same
  # mounts, and a shared credential would let any actor speak for another. The base file's
  # scaled `actor` is left out (profile "shared-actor"). For more actors: generate their
  # identities (`make compose-secrets ACTORS=4`) and add services actor-2, actor-3 like these.
  # (Written out in full: docker-compose 1.29 cannot `extends` a service with depends_on.)
  actor:
    profiles: ["shared-actor"]

  actor-0: &secure-actor
    image: ${TGS_IMAGE:-target-stacking:latest}
    depends_on: [zenoh]
    command: sh -c 'exec python -m launcher.keep -- actors --run "$$TGS_RUN" --run-dir "runs/$$TGS_RUN" --id "$$TGS_ACTOR" --stay $$TGS_ARGS'
    environment: &secure-actor-environment
      TGS_ACTOR: actor-0
      TGS_ALIVE: actor/actor-0
      TGS_CONNECT: "${TGS_SECURE_CONNECT:-tls/zenoh:7447}"
      TGS_ZENOH_CONFIG: /secrets/actor.json5
      TGS_RUN: ${TGS_RUN:-compose}
      TGS_ARGS: ${TGS_ARGS:-}
    volumes:
      - ${TGS_RUNS:-./runs}:/app/runs
      - ${TGS_SECRETS:-./secrets}/actor-0.json5:/secrets/actor.json5:ro
    stop_signal: SIGINT
    stop_grace_period: 40s
    restart: "no"
    healthcheck:
      test: ["CMD-SHELL", "python -m launcher.status --run \"$$TGS_RUN\" --alive \"$$TGS_ALIVE\" --seconds 5"]
      interval: 30s
      timeout: 20s
      retries: 3
      start_period: 60s

  actor-1:
    <<: *secure-actor
    environment: {<<: *secure-actor-environment, TGS_ACTOR: actor-1, TGS_ALIVE: actor/actor-1}
    volumes:
      - ${TGS_RUNS:-./runs}:/app/runs
      - ${TGS_SECRETS:-./secrets}/actor-1.json5:/secrets/actor.json5:ro
