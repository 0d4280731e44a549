# KubeRay RayJob: runs the smoke job on a fresh cluster and tears it down.
#   kubectl apply -f cluster/rayjob.yaml && kubectl logs -f job/omnipq-smoke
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
    headGroupSpec:
      rayStartParams: {dashboard-host: "0.0.0.0", num-cpus: "0", metrics-export-port: "8080"}
      template:
        spec:
          containers:
            - name: ray-head
              image: omnipq:cpu
              resources:
                limits: {cpu: "2", memory: 8Gi}
    workerGroupSpecs:
      - groupName: cpu
        replicas: 1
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
