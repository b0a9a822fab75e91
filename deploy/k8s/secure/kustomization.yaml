# The secure profile on Kubernetes: TLS only, a password per role, and the router's access
# control letting each role do only its own part (docs/SECURITY.md); each container mounts only
# its own role's Secret (its Zenoh config, which holds the CA), never the router's key or the
# other roles' passwords. Once, into secrets/ here (owner-only; never committed):
#
#   python -m launcher.security --out deploy/k8s/secure/secrets --run k8s --host zenoh \
#     --listen tls/0.0.0.0:7447 --connect tls/zenoh:7447 --mount /secrets --shared-actor
#   kubectl apply -k deploy/k8s/secure
#
# (--run must be the run's TGS_RUN: the access rules name the run's keys.) Actors share the
# actor role's credential (one Deployment of replicas); an actor with an identity of its own
# needs a Deployment and a Secret of its own (its <id>.json5, made with --actor ID).
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
namespace: tgs
bases:  # resources, in newer kustomize; Debian's kubectl 1.20 takes a directory only here
  - ../base
configMapGenerator:
  - name: run
    behavior: merge
    literals:
      - TGS_CONNECT=tls/zenoh:7447
secretGenerator:
  - name: router-secrets
    files: [secrets/router.json5, secrets/router.pem, secrets/router.key, secrets/ca.pem, secrets/passwords.txt]
  - name: replay-credential
    files: [secrets/replay.json5]
  - name: learner-credential
    files: [secrets/learner.json5]
  - name: evaluator-credential
    files: [secrets/evaluator.json5]
  - name: recorder-credential
    files: [secrets/recorder.json5]
  - name: launcher-credential
    files: [secrets/launcher.json5]
  - name: actor-credential
    files: [secrets/actor.json5]
patchesStrategicMerge:
  - router.yaml
  - home.yaml
  - actors.yaml
