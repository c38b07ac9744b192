# The actors: N replicas that roll out the learner's snapshot and send their windows over
# gRPC (TLS, token). None is given a slot: the learner hands each the lowest free one, so
# replicas need no numbering, and a replaced pod takes the slot its predecessor left.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: dpail-actors
  labels:
    app.kubernetes.io/name: dpail
    app.kubernetes.io/component: actor
spec:
  replicas: 2
  selector:
    matchLabels:
      app.kubernetes.io/name: dpail
      app.kubernetes.io/component: actor
  template:
    metadata:
      labels:
        app.kubernetes.io/name: dpail
        app.kubernetes.io/component: actor
      annotations:
        prometheus.io/scrape: "true"
        prometheus.io/port: "9100"
        prometheus.io/path: /metrics
    spec:
      securityContext:
        runAsUser: 1000
        runAsGroup: 1000
      containers:
        - name: actor
          image: dpail
          args:
            - actor
            - --config=/etc/dpail/config/run.toml
            - --learner=dpail-learner:50051
            - --idle-when-finished
            - --follow-resumes
            - --token-file=/etc/dpail/secret/token
            - --tls-ca=/etc/dpail/secret/ca.pem
            - --tls-domain=dpail-learner
            - --metrics-listen=0.0.0.0:9100
          ports:
            - name: metrics
              containerPort: 9100
          resources:
            requests:
              cpu: "1"
              memory: 1Gi
            limits:
              memory: 4Gi
          volumeMounts:
            - name: config
              mountPath: /etc/dpail/config
              readOnly: true
            - name: secrets
              mountPath: /etc/dpail/secret
              readOnly: true
      volumes:
        - name: config
          configMap:
            name: dpail-run
        - name: secrets
          secret:
            secretName: dpail-secrets
