# The whole cluster with Redis inside it:
#   cp deploy/k8s/redis.env.example deploy/k8s/redis.env   # then set the passwords
#   cp deploy/k8s/tokens.env.example deploy/k8s/tokens.env # then set the tokens
#   kubectl apply -k deploy/k8s
# For a Redis outside the cluster use overlays/external-redis instead.
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
namespace: twintune
resources:
  - base
  - redis
secretGenerator:
  # url: the coordinator's TWINTUNE_REDIS; twintune-password and
  # admin-password: the Redis ACL users (the url must carry twintune-password).
  - name: twintune-redis
    envs:
      - redis.env
  # operator, worker, rig: the coordinator's bearer tokens (TWINTUNE_*_TOKEN);
  # workers send the worker one.
  - name: twintune-tokens
    envs:
      - tokens.env
