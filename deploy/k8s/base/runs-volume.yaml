# The run directory (checkpoints, replay snapshot, test epochs, episode logs): it outlives the
# home's pod, so that a new Job with the same TGS_RUN continues the run.
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: runs
spec:
  accessModes: ["ReadWriteOnce"]
  resources:
    requests:
      storage: 20Gi
