# The learner: one pod (it owns the weights), its checkpoints on a volume of their own, a
# Service for gRPC (actors, `pmp status`, `pmp checkpoints`) and metrics.
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: learner-checkpoints
  labels:
    app.kubernetes.io/name: learner
    app.kubernetes.io/part-of: pmp-drl
spec:
  accessModes: ["ReadWriteOnce"]
  resources:
    requests:
      storage: 5Gi
---
apiVersion: v1
kind: Service
metadata:
  name: learner
  labels:
    app.kubernetes.io/name: learner
    app.kubernetes.io/part-of: pmp-drl
spec:
  selector:
    app.kubernetes.io/name: learner
  ports:
    - name: grpc
      port: 50052
      targetPort: grpc
      appProtocol: grpc
    - name: metrics
      port: 9102
      targetPort: metrics
---
apiVersion: apps/v1
kind: Deployment
metadata:
  name: learner
  labels:
    app.kubernetes.io/name: learner
    app.kubernetes.io/part-of: pmp-drl
spec:
  replicas: 1
  # One learner at a time: the old pod lets go of the volume before the new one starts.
  strategy:
    type: Recreate
  selector:
    matchLabels:
      app.kubernetes.io/name: learner
  template:
    metadata:
      labels:
        app.kubernetes.io/name: learner
        app.kubernetes.io/part-of: pmp-drl
      annotations:
        prometheus.io/scrape: "true"
        prometheus.io/port: "9102"
        prometheus.io/path: /metrics
    spec:
      # SIGTERM: the learner finishes its update and writes a checkpoint.
      terminationGracePeriodSeconds: 60
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        fsGroup: 10001
      containers:
        - name: learner
          image: pmp-drl:latest
          imagePullPolicy: IfNotPresent
          args: ["learner"]
          envFrom:
            - configMapRef:
                name: pmp-config
          env:
            - name: PMP_LISTEN
              value: 0.0.0.0:50052
            - name: PMP_METRICS_LISTEN
              value: 0.0.0.0:9102
            - name: PMP_OUT
              value: /var/lib/pmp/learner
            - name: PMP_CACHE
              value: /var/lib/pmp/learner/cache
            - name: PMP_AUTH_TOKENS
              value: /var/run/pmp/auth/tokens
            # TLS only, with the certificate of the pmp-tls Secret
            - name: PMP_TLS_CERT
              value: /var/run/pmp/tls/server.pem
            - name: PMP_TLS_KEY
              value: /var/run/pmp/tls/server.key
            # the learner samples and resets the replay: the admin role
            - name: PMP_TOKEN_FILE
              value: /var/run/pmp/auth/admin.token
          ports:
            - name: grpc
              containerPort: 50052
            - name: metrics
              containerPort: 9102
          startupProbe:
            exec:
              command: ["pmp", "health", "https://127.0.0.1:50052"]
            periodSeconds: 5
            failureThreshold: 60
          readinessProbe:
            exec:
              command: ["pmp", "health", "https://127.0.0.1:50052"]
            periodSeconds: 10
          livenessProbe:
            exec:
              command: ["pmp", "health", "https://127.0.0.1:50052"]
            periodSeconds: 20
            failureThreshold: 3
          resources:
            requests:
              cpu: "1"
              memory: 1Gi
            limits:
              cpu: "2"
              memory: 4Gi
          securityContext:
            allowPrivilegeEscalation: false
            capabilities:
              drop: ["ALL"]
          volumeMounts:
            - name: checkpoints
              mountPath: /var/lib/pmp/learner
            - name: auth
              mountPath: /var/run/pmp/auth
              readOnly: true
            - name: tls
              mountPath: /var/run/pmp/tls
              readOnly: true
      volumes:
        - name: checkpoints
          persistentVolumeClaim:
            claimName: learner-checkpoints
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
