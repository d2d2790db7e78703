# KubeRay RayJob: a Ray cluster is created, the study runs as the job's entrypoint, and the
# cluster is torn down when it finishes. Every node writes checkpoints and result shards to
# --storage, so it must be one shared POSIX file system (NFS / EFS / Filestore), mounted at the
# same path in every pod: result shards are published by atomic rename, which S3 lacks.
apiVersion: ray.io/v1
kind: RayJob
metadata:
  name: hilq-cluster-study
spec:
  entrypoint: hilq run tune_configs/cluster.yaml --address auto --storage /mnt/hilq
  shutdownAfterJobFinishes: true
  ttlSecondsAfterFinished: 600
  runtimeEnvYAML: |
    env_vars:
      RAY_USAGE_STATS_ENABLED: "0"
  rayClusterSpec:
    rayVersion: "2.61.0"
    headGroupSpec:
      rayStartParams:
        num-cpus: "0"  # the head only drives: trials and actors run on workers
      template:
        spec:
          containers:
            - name: ray-head
              image: ghcr.io/hilq/hilq:0.1.0  # built from docker/Dockerfile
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
          spec:
            containers:
              - name: ray-worker
                image: ghcr.io/hilq/hilq:0.1.0
                resources:
                  limits: {cpu: "8", memory: 32Gi}
                volumeMounts:
                  - {name: hilq-results, mountPath: /mnt/hilq}
            volumes:
              - name: hilq-results
                persistentVolumeClaim: {claimName: hilq-results-nfs}
