# The run's home: replay, learner, evaluator and recorder, each kept by launcher.keep (restarted
# inside its container with backoff when it fails or hangs, as `make run` does), and the monitor
# (the progress bar, training.rrd, and the run's exit code). One pod, so that all of them share
# the run directory's volume (ReadWriteOnce). The Job completes when every container has
# exited 0: the final test epoch is in. A container exits 1 only when its service failed 5
# times in 5 minutes; the pod is not restarted then (restartPolicy Never, backoffLimit 0):
# read its logs, fix, and apply again (the same TGS_RUN continues the run).
# Readiness asks the bus for the service's liveliness token; there is no liveness probe on
# purpose: launcher.keep already restarts a hung service, and a probe that kills a container on
# a token missing from one query (possible under load: docs/RELIABILITY.md) would lose work.
apiVersion: batch/v1
kind: Job
metadata:
  name: home
spec:
  backoffLimit: 0
  template:
    metadata:
      labels:
        app.kubernetes.io/component: home
    spec:
      restartPolicy: Never
      terminationGracePeriodSeconds: 40  # SIGTERM: the learner saves a checkpoint, replay a snapshot
      securityContext:
        runAsNonRoot: true
        runAsUser: 1000  # the image's user, tgs
        runAsGroup: 1000
        fsGroup: 1000    # the run directory's volume writable by it
      volumes:
        - name: runs
          persistentVolumeClaim:
            claimName: runs
      containers:
        - name: replay
          image: target-stacking
          command: ["sh", "-c", 'exec python -m launcher.keep -- replay --run "$TGS_RUN" --run-dir "runs/$TGS_RUN" $TGS_ARGS']
          envFrom:
            - configMapRef:
                name: run
          volumeMounts:
            - name: runs
              mountPath: /app/runs
          resources:
            requests: {cpu: "1", memory: 2Gi}
          readinessProbe:
            exec:
              command: ["sh", "-c", 'python -m launcher.status --run "$TGS_RUN" --alive replay/0 --seconds 5']
            initialDelaySeconds: 30
            periodSeconds: 30
            timeoutSeconds: 20
        - name: learner
          image: target-stacking
          command: ["sh", "-c", 'exec python -m launcher.keep -- learner --run "$TGS_RUN" --run-dir "runs/$TGS_RUN" $TGS_ARGS']
          envFrom:
            - configMapRef:
                name: run
          volumeMounts:
            - name: runs
              mountPath: /app/runs
          resources:
            requests: {cpu: "1", memory: 2Gi}
          readinessProbe:
            exec:
              command: ["sh", "-c", 'python -m launcher.status --run "$TGS_RUN" --alive learner/0 --seconds 5']
            initialDelaySeconds: 30
            periodSeconds: 30
            timeoutSeconds: 20
        - name: evaluator
          image: target-stacking
          command: ["sh", "-c", 'exec python -m launcher.keep -- evaluator --run "$TGS_RUN" --run-dir "runs/$TGS_RUN" $TGS_ARGS']
          envFrom:
            - configMapRef:
                name: run
          volumeMounts:
            - name: runs
              mountPath: /app/runs
          resources:
            requests: {cpu: "500m", memory: 1Gi}
          readinessProbe:
            exec:
              command: ["sh", "-c", 'python -m launcher.status --run "$TGS_RUN" --alive evaluator/0 --seconds 5']
            initialDelaySeconds: 30
            periodSeconds: 30
            timeoutSeconds: 20
        - name: recorder
          image: target-stacking
          command: ["sh", "-c", 'exec python -m launcher.keep -- recorder --run "$TGS_RUN" --run-dir "runs/$TGS_RUN" $TGS_ARGS']
          envFrom:
            - configMapRef:
                name: run
          volumeMounts:
            - name: runs
              mountPath: /app/runs
          resources:
            requests: {cpu: "500m", memory: 1Gi}
          readinessProbe:
            exec:
              command: ["sh", "-c", 'python -m launcher.status --run "$TGS_RUN" --alive recorder/0 --seconds 5']
            initialDelaySeconds: 30
            periodSeconds: 30
            timeoutSeconds: 20
        - name: monitor
          image: target-stacking
          command: ["sh", "-c", 'exec python -m launcher.monitor --run "$TGS_RUN" --run-dir "runs/$TGS_RUN"']
          envFrom:
            - configMapRef:
                name: run
          volumeMounts:
            - name: runs
              mountPath: /app/runs
          resources:
            requests: {cpu: "100m", memory: 512Mi}
