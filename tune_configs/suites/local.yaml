# The local suite: HazardGrid under shift (local_shift.yaml), LavaGap and Dynamic-Obstacles,
# each a study of its own run in this order (each resumes as `hilq run` does), then one report:
# the paper's claims in every study's training env and test conditions
# (results/suite_local/report.md). `hilq suite tune_configs/suites/local.yaml`
suite: suite_local
storage: results
studies: [../local_shift.yaml, ../local_lavagap.yaml, ../local_dynamic_obstacles.yaml]
