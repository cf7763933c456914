# Actors: stateless, as many as wanted (`kubectl -n pmp-drl scale deploy/actor --replicas=N`),
# spread over the nodes. Each one's id is its pod name. An actor reconnects with backoff, so
# it may start before the replay and the learner are ready.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: actor
  labels:
    app.kubernetes.io/name: actor
    app.kubernetes.io/part-of: pmp-drl
spec:
  replicas: 2
  selector:
    matchLabels:
      app.kubernetes.io/name: actor
  template:
    metadata:
      labels:
        app.kubernetes.io/name: actor
        app.kubernetes.io/part-of: pmp-drl
      annotations:
        prometheus.io/scrape: "true"
        prometheus.io/port: "9103"
        prometheus.io/path: /metrics
    spec:
      terminationGracePeriodSeconds: 30
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
      topologySpreadConstraints:
        - maxSkew: 1
          topologyKey: kubernetes.io/hostname
          whenUnsatisfiable: ScheduleAnyway
          labelSelector:
            matchLabels:
              app.kubernetes.io/name: actor
      containers:
        - name: actor
          image: pmp-drl:latest
          imagePullPolicy: IfNotPresent
          args: ["actor"]
          envFrom:
            - configMapRef:
                name: pmp-config
          env:
            - name: PMP_ACTOR_ID
              valueFrom:
                fieldRef:
                  fieldPath: metadata.name
            - name: PMP_METRICS_LISTEN
              value: 0.0.0.0:9103
            - name: PMP_TOKEN_FILE
              value: /var/run/pmp/auth/actor.token
          ports:
            - name: metrics
              containerPort: 9103
          # An actor serves no gRPC; its metrics endpoint tells that it runs.
          readinessProbe:
            httpGet:
              path: /metrics
              port: metrics
            periodSeconds: 10
          livenessProbe:
            httpGet:
              path: /metrics
              port: metrics
            initialDelaySeconds: 30
            periodSeconds: 20
            failureThreshold: 3
          resources:
            requests:
              cpu: 500m
              memory: 512Mi
            limits:
              cpu: "1"
              memory: 2Gi
          securityContext:
            allowPrivilegeEscalation: false
            capabilities:
              drop: ["ALL"]
          volumeMounts:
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
        # the CA only: an actor checks the servers, it holds no server key
        - name: tls
          secret:
            secretName: pmp-tls
            defaultMode: 0440
            items:
              - key: ca.pem
                path: ca.pem
