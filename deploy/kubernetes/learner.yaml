# The learner: one replica whose run folder lives on its own volume, so a replaced pod goes on
# from the newest checkpoint (--resume-if-present). gRPC (TLS + token) on 50051 through the
# Service `dpail-learner`; grpc.health.v1 alone, plaintext, on 50052 for the probes (they
# speak neither TLS nor tokens): readiness asks "" (SERVING while the run takes data),
# liveness asks "liveness" (SERVING as long as the process serves, ended run included);
# Prometheus text on 9100.
apiVersion: v1
kind: Service
metadata:
  name: dpail-learner
  labels:
    app.kubernetes.io/name: dpail
    app.kubernetes.io/component: learner
spec:
  selector:
    app.kubernetes.io/name: dpail
    app.kubernetes.io/component: learner
  # Actors may connect during the warm start, before the learner reports ready.
  publishNotReadyAddresses: true
  ports:
    - name: grpc
      port: 50051
      targetPort: grpc
    - name: metrics
      port: 9100
      targetPort: metrics
---
apiVersion: apps/v1
kind: StatefulSet
metadata:
  name: dpail-learner
  labels:
    app.kubernetes.io/name: dpail
    app.kubernetes.io/component: learner
spec:
  replicas: 1
  serviceName: dpail-learner
  selector:
    matchLabels:
      app.kubernetes.io/name: dpail
      app.kubernetes.io/component: learner
  template:
    metadata:
      labels:
        app.kubernetes.io/name: dpail
        app.kubernetes.io/component: learner
      annotations:
        prometheus.io/scrape: "true"
        prometheus.io/port: "9100"
        prometheus.io/path: /metrics
    spec:
      securityContext:
        runAsUser: 1000
        runAsGroup: 1000
        fsGroup: 1000
      containers:
        - name: learner
          image: dpail
          args:
            - learner
            - --config=/etc/dpail/config/run.toml
            - --run-dir=/var/lib/dpail/run
            - --listen=0.0.0.0:50051
            - --allow-remote
            - --token-file=/etc/dpail/secret/token
            - --tls-cert=/etc/dpail/secret/learner.pem
            - --tls-key=/etc/dpail/secret/learner-key.pem
            - --health-listen=0.0.0.0:50052
            - --metrics-listen=0.0.0.0:9100
            - --resume-if-present
            # Keep serving the final status once the run is done (a pod that exits restarts).
            - --linger-s=86400
          ports:
            - name: grpc
              containerPort: 50051
            - name: health
              containerPort: 50052
            - name: metrics
              containerPort: 9100
          readinessProbe:
            grpc:
              port: 50052
            periodSeconds: 5
          livenessProbe:
            grpc:
              port: 50052
              service: liveness
            initialDelaySeconds: 30
            periodSeconds: 10
            failureThreshold: 6
          resources:
            requests:
              cpu: "2"
              memory: 2Gi
            limits:
              memory: 8Gi
          volumeMounts:
            - name: config
              mountPath: /etc/dpail/config
              readOnly: true
            - name: secrets
              mountPath: /etc/dpail/secret
              readOnly: true
            - name: run
              mountPath: /var/lib/dpail
      volumes:
        - name: config
          configMap:
            name: dpail-run
        - name: secrets
          secret:
            secretName: dpail-secrets
  volumeClaimTemplates:
    - metadata:
        name: run
      spec:
        accessModes: [ReadWriteOnce]
        resources:
          requests:
            storage: 5Gi
