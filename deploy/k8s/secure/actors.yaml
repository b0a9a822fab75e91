apiVersion: apps/v1
kind: Deployment
metadata:
  name: actor
spec:
  template:
    spec:
      securityContext:
        fsGroup: 1000
      volumes:
        - name: actor-credential
          secret:
            secretName: actor-credential
            defaultMode: 288  # 0440: the image's user reads it through fsGroup
      containers:
        - name: actor
          env:
            - name: TGS_ZENOH_CONFIG
              value: /secrets/actor.json5
          volumeMounts:
            - name: actor-credential
              mountPath: /secrets
              readOnly: true
