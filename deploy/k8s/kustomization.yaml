# kubectl apply -k deploy/k8s
# The image: push it to a registry the cluster pulls from, then, e.g.
#   (cd deploy/k8s && kustomize edit set image pmp-drl=registry.example.com/pmp-drl:0.1.0)
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
namespace: pmp-drl
resources:
  - namespace.yaml
  - configmap.yaml
  - replay.yaml
  - learner.yaml
  - actor.yaml
images:
  - name: pmp-drl
    newTag: latest
