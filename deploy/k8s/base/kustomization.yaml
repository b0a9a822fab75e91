# One run on Kubernetes: the Zenoh router as a Service, the run's home (replay, learner,
# evaluator, recorder and the monitor) as a Job on a persistent volume, actors as a Deployment.
#
#   kubectl apply -k deploy/k8s/base          # or deploy/k8s/secure (TLS, a credential per role)
#   kubectl -n tgs logs -f job/home -c monitor   # the progress bar
#   kubectl -n tgs wait --for=condition=complete --timeout=24h job/home
#   kubectl -n tgs scale deployment/actor --replicas=8
#
# The run's flags are TGS_ARGS below (the same as `make run`'s); its name TGS_RUN. The image is
# the project's (docker build -t target-stacking:latest .), pushed where the cluster pulls
# from: `kustomize edit set image target-stacking=REGISTRY/target-stacking:TAG`.
# Checked offline by tests/test_kubernetes.py (rendered with `kubectl kustomize`); not yet run on a
# live cluster.
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
namespace: tgs
# commonLabels and patchesStrategicMerge, not their newer forms: Debian's kubectl (1.20, the
# client `make test` installs) knows only these; newer ones accept them with a warning.
commonLabels:
  app.kubernetes.io/part-of: target-stacking
resources:
  - namespace.yaml
  - router.yaml
  - runs-volume.yaml
  - home.yaml
  - actors.yaml
  - network-policy.yaml
configMapGenerator:
  - name: run
    literals:
      - TGS_RUN=k8s
      - TGS_ARGS=
      - TGS_CONNECT=tcp/zenoh:7447
images:
  - name: target-stacking
    newTag: latest
