# KubeRay RayJob: runs the smoke job on a fresh cluster and tears it down.
#   kubectl apply -f cluster/rayjob.yaml && kubectl logs -f job/omnipq-smoke
# The smoke job generates its synthetic data on the head, so it runs on the head alone
# (2 CPUs: 2 workers x 0.5 + a GMF actor of 0.25 per worker + data tasks). A job with worker pods needs its
# pools and checkpoints on shared storage: add to the entrypoint
#   --set 'data.train="s3://bucket/scannet/train"' --set 'ray.storage_path="s3://bucket/runs"'
# and the autoscaler starts CPU / GPU worker pods for it.
apiVersion: ray.io/v1
kind: RayJob
metadata:
  name: omnipq-smoke
spec:
  entrypoint: python -m omnipq.job --config jobs/smoke.toml
  shutdownAfterJobFinishes: true
  ttlSecondsAfterFinished: 600
  backoffLimit: 0
  runtimeEnvYAML: |
    env_vars:
      OMP_NUM_THREADS: "1"
  rayClusterSpec:
    rayVersion: "2.61.0"
    authOptions: {mode: token}   # KubeRay makes the token Secret and sets it on every pod
    enableInTreeAutoscaling: true
    headGroupSpec:
      rayStartParams: {dashboard-host: "0.0.0.0", num-cpus: "2", metrics-export-port: "8080"}
      template:
        spec:
          containers:
            - name: ray-head
              image: omnipq:cpu
              resources:
                limits: {cpu: "2", memory: 8Gi}
    workerGroupSpecs:
      - groupName: cpu
        replicas: 0
        minReplicas: 0
        maxReplicas: 4
        rayStartParams: {metrics-export-port: "8080"}
        template:
          spec:
            containers:
              - name: ray-worker
                image: omnipq:cpu
                resources:
                  limits: {cpu: "4", memory: 16Gi}
      - groupName: gpu
        replicas: 0
        minReplicas: 0
        maxReplicas: 2
        rayStartParams: {metrics-export-port: "8080"}
        template:
          spec:
            containers:
              - name: ray-worker
                image: omnipq:gpu
                resources:
                  limits: {cpu: "8", memory: 48Gi, nvidia.com/gpu: "1"}
