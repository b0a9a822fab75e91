# Only the run's own pods reach the router, and nothing reaches the run's other pods (they listen
# on nothing: every service is a client of the router). Needs a network plugin that enforces
# NetworkPolicy (Calico, Cilium ...); without one these are accepted and ignored.
apiVersion: networking.k8s.io/v1
kind: NetworkPolicy
metadata:
  name: router-admits-the-run
spec:
  podSelector:
    matchLabels:
      app.kubernetes.io/component: router
  policyTypes: ["Ingress"]
  ingress:
    - from:
        - podSelector:
            matchLabels:
              app.kubernetes.io/part-of: target-stacking
      ports:
        - protocol: TCP
          port: 7447
---
apiVersion: networking.k8s.io/v1
kind: NetworkPolicy
metadata:
  name: no-ingress-to-services
spec:
  podSelector:
    matchExpressions:
      - {key: app.kubernetes.io/component, operator: In, values: [home, actor]}
  policyTypes: ["Ingress"]
  ingress: []
