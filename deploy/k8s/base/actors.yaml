# Actors: as many replicas as wanted (kubectl scale deployment/actor --replicas=N); each plays
# under its pod's name as its id (actor-<hash>-<suffix>), its seed and exploration following
# that id. --stay: an actor that has spent the run's budget waits for the run's end instead of
# exiting (a Deployment would start it again). Once the home's Job is complete, delete the
# actors with the rest (kubectl delete -k ...). In the base profile every actor is trusted by
# the network policy alone; in the secure one they share the actor role's credential (one
# identity per actor would need one Deployment per actor: docs/SECURITY.md).
apiVersion: apps/v1
kind: Deployment
metadata:
  name: actor
spec:
  replicas: 2
  selector:
    matchLabels:
      app.kubernetes.io/component: actor
  template:
    metadata:
      labels:
        app.kubernetes.io/component: actor
    spec:
      terminationGracePeriodSeconds: 40
      securityContext:
        runAsNonRoot: true
        runAsUser: 1000
        runAsGroup: 1000
      containers:
        - name: actor
          image: target-stacking
          command: ["sh", "-c", 'exec python -m launcher.keep -- actors --run "$TGS_RUN" --run-dir "runs/$TGS_RUN" --id "$POD_NAME" --stay $TGS_ARGS']
          env:
            - name: POD_NAME
              valueFrom:
                fieldRef:
                  fieldPath: metadata.name
          envFrom:
            - configMapRef:
                name: run
          resources:
            requests: {cpu: "1", memory: 1Gi}
          readinessProbe:
            exec:
              command: ["sh", "-c", 'python -m launcher.status --run "$TGS_RUN" --alive "actor/$POD_NAME" --seconds 5']
            initialDelaySeconds: 30
            periodSeconds: 30
            timeoutSeconds: 20
