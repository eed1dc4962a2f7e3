# A RayJob running one experiment spec on the `racing` RayCluster. The entrypoint is the same
# command a user runs; the code comes with the image (working_dir excludes /platform/ for the
# workers, see DESIGN.md), the spec from a ConfigMap mounted at /specs.
apiVersion: ray.io/v1
kind: RayJob
metadata:
  name: racing-quickstart
spec:
  entrypoint: python -m platform.submit /specs/quickstart.yaml --address auto --storage /data/racing
  clusterSelector:
    ray.io/cluster: racing
  submissionMode: K8sJobMode
  shutdownAfterJobFinishes: false
  ttlSecondsAfterFinished: 600
  activeDeadlineSeconds: 86400
  runtimeEnvYAML: |
    working_dir: /app
    excludes: ["/platform/", "/.git/", "*.mcap", "*.parquet"]
    env_vars:
      RAY_AUTH_MODE: token
