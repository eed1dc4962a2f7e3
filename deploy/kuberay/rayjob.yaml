# A RayJob running one experiment spec on the `racing` RayCluster. The entrypoint is the same
# command a user runs; the code comes with the image (/app), the spec from a ConfigMap mounted at
# /specs. Two runtime envs, as for `platform.submit --detach`:
# - this one, the job's, is the entrypoint's: its working dir must hold platform/ (the entrypoint is
#   `python -m platform.submit`), so it does NOT exclude /platform/;
# - the workers get the one the driver passes to ray.init (platform/runner.py: working_dir without
#   /platform/, see docs/ARCHITECTURE.md, the name trap), which replaces the job's for them because the driver
#   sets RAY_OVERRIDE_JOB_RUNTIME_ENV=1.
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
    excludes: ["/.git/", "/.venv/", "/runs/", "*.mcap", "*.parquet", "*.duckdb", "*.pt", "__pycache__/"]
    env_vars:
      RAY_AUTH_MODE: token
      RAY_OVERRIDE_JOB_RUNTIME_ENV: "1"
