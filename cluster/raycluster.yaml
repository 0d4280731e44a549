# KubeRay RayCluster with a CPU and a GPU worker group: kubectl apply -f cluster/raycluster.yaml
apiVersion: ray.io/v1
kind: RayCluster
metadata:
  name: omnipq
spec:
  rayVersion: "2.61.0"
  authOptions: {mode: token}   # KubeRay v1.5.1+: a token Secret, set on every pod
  enableInTreeAutoscaling: true
  headGroupSpec:
    rayStartParams:
      dashboard-host: "0.0.0.0"
      metrics-export-port: "8080"
      num-cpus: "0"          # keep training off the head
    template:
      spec:
        containers:
          - name: ray-head
            image: omnipq:cpu
            ports:
              - {containerPort: 6379, name: gcs}
              - {containerPort: 8265, name: dashboard}
              - {containerPort: 8080, name: metrics}
            resources:
              limits: {cpu: "2", memory: 8Gi}
              requests: {cpu: "2", memory: 8Gi}
  workerGroupSpecs:
    - groupName: cpu
      replicas: 2
      minReplicas: 1
      maxReplicas: 8
      rayStartParams:
        metrics-export-port: "8080"
      template:
        spec:
          containers:
            - name: ray-worker
              image: omnipq:cpu
              resources:
                limits: {cpu: "8", memory: 32Gi}
                requests: {cpu: "8", memory: 32Gi}
    - groupName: gpu
      replicas: 0
      minReplicas: 0
      maxReplicas: 4
      rayStartParams:
        metrics-export-port: "8080"
      template:
        spec:
          containers:
            - name: ray-worker
              image: omnipq:gpu
              resources:
                limits: {cpu: "8", memory: 48Gi, nvidia.com/gpu: "1"}
                requests: {cpu: "8", memory: 48Gi, nvidia.com/gpu: "1"}
