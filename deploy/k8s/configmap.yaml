# Settings shared by the services, as the environment variables of `pmp replay|learner|actor`
# (each command's --help lists all of them). Addresses are the Services of this namespace.
# Edit and `kubectl apply -k deploy/k8s`, then restart what should pick the change up, e.g.
# `kubectl -n pmp-drl rollout restart deploy/actor`.
apiVersion: v1
kind: ConfigMap
metadata:
  name: pmp-config
  labels:
    app.kubernetes.io/part-of: pmp-drl
data:
  PMP_LOG: info
  PMP_TORCH_THREADS: "1"
  # TLS only: the servers show the pmp-tls Secret's certificate, every client (the learner
  # toward the replay, the actors, the probes' `pmp health`) checks it against its CA
  PMP_REPLAY_ADDR: https://replay:50051
  PMP_LEARNER_ADDR: https://learner:50052
  PMP_TLS_CA: /var/run/pmp/tls/ca.pem
  PMP_REPLAY_CAPACITY: "100000"
  PMP_ENVS: "16"
