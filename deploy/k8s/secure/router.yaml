apiVersion: apps/v1
kind: Deployment
metadata:
  name: router
spec:
  template:
    spec:
      volumes:
        - name: router-secrets
          secret:
            secretName: router-secrets
            defaultMode: 256  # 0400
      containers:
        - name: zenoh
          args: ["-c", "/secrets/router.json5"]
          volumeMounts:
            - name: router-secrets
              mountPath: /secrets
              readOnly: true
