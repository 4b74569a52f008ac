# The cluster without its own Redis: the coordinator uses the Redis at the URL
# in redis.env (copy redis.env.example); tokens.env as in ../../tokens.env.example. Builds from ../../base, which has no
# Redis in it, so there is no StatefulSet, headless Service or Redis ConfigMap
# to remove; the Secret twintune-redis here carries only the url.
#   kubectl apply -k deploy/k8s/overlays/external-redis
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
namespace: twintune
resources:
  - ../../base
secretGenerator:
  - name: twintune-redis
    envs:
      - redis.env
  # operator, worker, rig: the coordinator's bearer tokens (TWINTUNE_*_TOKEN);
  # workers send the worker one.
  - name: twintune-tokens
    envs:
      - tokens.env
