# The replay service: one pod with its own volume for the snapshot that makes it durable
# across restarts. The headless Service gives it a stable name (replay, replay-0.replay).
apiVersion: v1
kind: Service
metadata:
  name: replay
  labels:
    app.kubernetes.io/name: replay
    app.kubernetes.io/part-of: pmp-drl
spec:
  clusterIP: None
  selector:
    app.kubernetes.io/name: replay
  ports:
    - name: grpc
      port: 50051
      targetPort: grpc
      appProtocol: grpc
    - name: metrics
      port: 9101
      targetPort: metrics
---
apiVersion: apps/v1
kind: StatefulSet
metadata:
  name: replay
  labels:
    app.kubernetes.io/name: replay
    app.kubernetes.io/part-of: pmp-drl
spec:
  serviceName: replay
  replicas: 1
  selector:
    matchLabels:
      app.kubernetes.io/name: replay
  template:
    metadata:
      labels:
        app.kubernetes.io/name: replay
        app.kubernetes.io/part-of: pmp-drl
      annotations:
        prometheus.io/scrape: "true"
        prometheus.io/port: "9101"
        prometheus.io/path: /metrics
    spec:
      # SIGTERM: the replay stops taking inserts and writes its snapshot.
      terminationGracePeriodSeconds: 60
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        fsGroup: 10001
      containers:
        - name: replay
          image: pmp-drl:latest
          imagePullPolicy: IfNotPresent
          args: ["replay"]
          envFrom:
            - configMapRef:
                name: pmp-config
          env:
            - name: PMP_LISTEN
              value: 0.0.0.0:50051
            - name: PMP_METRICS_LISTEN
              value: 0.0.0.0:9101
            - name: PMP_REPLAY_SNAPSHOT
              value: /var/lib/pmp/replay/snapshot
            - name: PMP_AUTH_TOKENS
              value: /var/run/pmp/auth/tokens
            # TLS only, with the certificate of the pmp-tls Secret
            - name: PMP_TLS_CERT
              value: /var/run/pmp/tls/server.pem
            - name: PMP_TLS_KEY
              value: /var/run/pmp/tls/server.key
          ports:
            - name: grpc
              containerPort: 50051
            - name: metrics
              containerPort: 9101
          startupProbe:
            exec:
              command: ["pmp", "health", "https://127.0.0.1:50051"]
            periodSeconds: 5
            failureThreshold: 60
          readinessProbe:
            exec:
              command: ["pmp", "health", "https://127.0.0.1:50051"]
            periodSeconds: 10
          livenessProbe:
            exec:
              command: ["pmp", "health", "https://127.0.0.1:50051"]
            periodSeconds: 20
            failureThreshold: 3
          resources:
            requests:
              cpu: 250m
              memory: 512Mi
            limits:
              cpu: "1"
              memory: 2Gi
          securityContext:
            allowPrivilegeEscalation: false
            capabilities:
              drop: ["ALL"]
          volumeMounts:
            - name: data
              mountPath: /var/lib/pmp/replay
            - name: auth
              mountPath: /var/run/pmp/auth
              readOnly: true
            - name: tls
              mountPath: /var/run/pmp/tls
              readOnly: true
      volumes:
        - name: auth
          secret:
            secretName: pmp-auth
            defaultMode: 0440
        - name: tls
          secret:
            secretName: pmp-tls
            defaultMode: 0440
            items:
              - key: ca.pem
                path: ca.pem
              - key: server.pem
                path: server.pem
              - key: server.key
                path: server.key
  volumeClaimTemplates:
    - metadata:
        name: data
        labels:
          app.kubernetes.io/name: replay
          app.kubernetes.io/part-of: pmp-drl
      spec:
        accessModes: ["ReadWriteOnce"]
        resources:
          requests:
            storage: 5Gi
