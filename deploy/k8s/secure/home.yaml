apiVersion: batch/v1
kind: Job
metadata:
  name: home
spec:
  template:
    spec:
      volumes:
        - name: replay-credential
          secret:
            secretName: replay-credential
            defaultMode: 288  # 0440: the image's user reads it through fsGroup
        - name: learner-credential
          secret:
            secretName: learner-credential
            defaultMode: 288  # 0440: the image's user reads it through fsGroup
        - name: evaluator-credential
          secret:
            secretName: evaluator-credential
            defaultMode: 288  # 0440: the image's user reads it through fsGroup
        - name: recorder-credential
          secret:
            secretName: recorder-credential
            defaultMode: 288  # 0440: the image's user reads it through fsGroup
        - name: launcher-credential
          secret:
            secretName: launcher-credential
            defaultMode: 288  # 0440: the image's user reads it through fsGroup
      containers:
        - name: replay
          env:
            - name: TGS_ZENOH_CONFIG
              value: /secrets/replay.json5
          volumeMounts:
            - name: replay-credential
              mountPath: /secrets
              readOnly: true
        - name: learner
          env:
            - name: TGS_ZENOH_CONFIG
              value: /secrets/learner.json5
          volumeMounts:
            - name: learner-credential
              mountPath: /secrets
              readOnly: true
        - name: evaluator
          env:
            - name: TGS_ZENOH_CONFIG
              value: /secrets/evaluator.json5
          volumeMounts:
            - name: evaluator-credential
              mountPath: /secrets
              readOnly: true
        - name: recorder
          env:
            - name: TGS_ZENOH_CONFIG
              value: /secrets/recorder.json5
          volumeMounts:
            - name: recorder-credential
              mountPath: /secrets
              readOnly: true
        - name: monitor
          env:
            - name: TGS_ZENOH_CONFIG
              value: /secrets/launcher.json5
          volumeMounts:
            - name: launcher-credential
              mountPath: /secrets
              readOnly: true
