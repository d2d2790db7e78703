# The whole suite at the paper's scale, for a Ray cluster: HazardGrid under shift, LavaGap and
# Dynamic-Obstacles (cluster_*.yaml: 6 independent replicates each, 42 trials per study), then
# one claims-by-condition report. Storage must be a shared POSIX path (NFS/EFS):
#   hilq suite tune_configs/suites/cluster.yaml --address auto --storage /mnt/hilq
suite: suite_cluster
storage: /mnt/hilq
studies: [../cluster_shift.yaml, ../cluster_lavagap.yaml, ../cluster_dynamic_obstacles.yaml]
