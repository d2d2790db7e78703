# KubeRay RayJob: a Ray cluster is created, the study runs as the job's entrypoint, and the
# cluster is torn down when it finishes. Every node writes checkpoints and result shards to
# --storage, so it must be one shared POSIX file system (NFS / EFS / Filestore), mounted at the
# same path in every pod: result shards are published by atomic rename, which S3 lacks.
#
# Security: anything that reaches a Ray head's GCS (6379) or job API (8265) can run code on
# the cluster. Every Ray container runs with token authentication (RAY_AUTH_MODE=token, the
# token from a Secret you create once:
#   kubectl create secret generic hilq-ray-auth --from-literal=auth_token="$(openssl rand -hex 32)"
# ), no Service exposes the head outside the cluster, and the NetworkPolicy at the end admits
# traffic to Ray pods only from pods of this Ray cluster. Reach the dashboard with
#   kubectl port-forward <head-pod> 8265:8265   (then http://127.0.0.1:8265, token required)
apiVersion: ray.io/v1
kind: RayJob
metadata:
  name: hilq-cluster-study
spec:
  entrypoint: hilq run tune_configs/cluster.yaml --address auto --storage /mnt/hilq
  shutdownAfterJobFinishes: true
  ttlSecondsAfterFinished: 600
  # The pod that submits the entrypoint to the job API: it needs the token, and the label.
  submitterPodTemplate:
    metadata:
      labels: {app: hilq-ray}
    spec:
      restartPolicy: Never
      containers:
        - name: ray-job-submitter
          image: ghcr.io/hilq/hilq:0.1.0
          env:
            - {name: RAY_AUTH_MODE, value: token}
            - name: RAY_AUTH_TOKEN
              valueFrom: {secretKeyRef: {name: hilq-ray-auth, key: auth_token}}
  runtimeEnvYAML: |
    env_vars:
      RAY_USAGE_STATS_ENABLED: "0"
  rayClusterSpec:
    rayVersion: "2.61.0"
    headGroupSpec:
      rayStartParams:
        num-cpus: "0"  # the head only drives: trials and actors run on workers
      template:
        metadata:
          labels: {app: hilq-ray}  # what the NetworkPolicy below admits
        spec:
          containers:
            - name: ray-head
              image: ghcr.io/hilq/hilq:0.1.0  # built from docker/Dockerfile
              env:
                - {name: RAY_AUTH_MODE, value: token}
                - name: RAY_AUTH_TOKEN
                  valueFrom: {secretKeyRef: {name: hilq-ray-auth, key: auth_token}}
              resources:
                limits: {cpu: "4", memory: 16Gi}
              ports:
                - {containerPort: 6379, name: gcs}
                - {containerPort: 8265, name: dashboard}
              volumeMounts:
                - {name: hilq-results, mountPath: /mnt/hilq}
          volumes:
            - name: hilq-results
              persistentVolumeClaim: {claimName: hilq-results-nfs}  # ReadWriteMany
    workerGroupSpecs:
      - groupName: cpu-workers
        replicas: 8
        minReplicas: 1
        maxReplicas: 16
        rayStartParams: {}
        template:
          metadata:
            labels: {app: hilq-ray}
          spec:
            containers:
              - name: ray-worker
                image: ghcr.io/hilq/hilq:0.1.0
                env:
                  - {name: RAY_AUTH_MODE, value: token}
                  - name: RAY_AUTH_TOKEN
                    valueFrom: {secretKeyRef: {name: hilq-ray-auth, key: auth_token}}
                resources:
                  limits: {cpu: "8", memory: 32Gi}
                volumeMounts:
                  - {name: hilq-results, mountPath: /mnt/hilq}
            volumes:
              - name: hilq-results
                persistentVolumeClaim: {claimName: hilq-results-nfs}
---
# Only pods of this Ray cluster may talk to its pods (GCS, dashboard/job API, object transfer).
apiVersion: networking.k8s.io/v1
kind: NetworkPolicy
metadata:
  name: hilq-ray-internal-only
spec:
  podSelector:
    matchLabels: {app: hilq-ray}
  policyTypes: [Ingress]
  ingress:
    - from:
        - podSelector:
            matchLabels: {app: hilq-ray}
