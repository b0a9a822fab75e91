# The official Zenoh router, as in docker-compose.yml: no REST API (anyone who reached it could
# read and write the bus), no shared memory, room for 4,096 handshakes at once.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: router
spec:
  replicas: 1
  selector:
    matchLabels:
      app.kubernetes.io/component: router
  template:
    metadata:
      labels:
        app.kubernetes.io/component: router
    spec:
      containers:
        - name: zenoh
          image: eclipse/zenoh:1.10.2
          args: ["--listen", "tcp/0.0.0.0:7447", "--no-multicast-scouting", "--rest-http-port", "none",
                 "--cfg=transport/shared_memory/enabled:false", "--cfg=transport/unicast/accept_pending:4096",
                 "--cfg=transport/unicast/accept_timeout:5000"]
          ports:
            - name: zenoh
              containerPort: 7447
          readinessProbe:
            tcpSocket:
              port: zenoh
            periodSeconds: 10
---
apiVersion: v1
kind: Service
metadata:
  name: zenoh  # the services' TGS_CONNECT: tcp/zenoh:7447
spec:
  selector:
    app.kubernetes.io/component: router
  ports:
    - name: zenoh
      port: 7447
      targetPort: zenoh
