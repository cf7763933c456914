# Everything of PMP-DRL lives in one namespace (kustomization.yaml sets it on every resource).
apiVersion: v1
kind: Namespace
metadata:
  name: pmp-drl
  labels:
    app.kubernetes.io/part-of: pmp-drl
