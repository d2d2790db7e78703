# payoff.yaml with the `success` rule: among the taus in the 0.2-0.4 queries-per-episode band,
# the one with the best validation success (payoff.yaml picks by querying accuracy, which for
# a hazard score is not what wins episodes). Fewer methods (entropy, the two risk scores), the
# same agents, estimators' data and seeds, so its stage-2 outputs can be copied from a payoff
# study: copy `train/` and `epinet/` into `results/payoff_success/` before the first run.
study: payoff_success
storage: results
methods: [random, entropy, risk, risk_hazard]
seeds: {epinet_data: 100000, risk_data: 200000, validation: 500000, test: 1000000, test_role: development}
train:
  members: 2
  env_steps: 300000
  max_seq_len: 8
  num_envs_per_env_runner: 32
  checkpoint_every: 20
  compute_dtype: auto
  ppo:
    lr: 5.0e-4
    lr_final: 5.0e-5
    entropy_coeff: 0.12
    entropy_coeff_final: 0.0
    num_epochs: 4
    minibatch_size: 256
epinet: {data_steps: 20000, epochs: 50}
epinet_ref: {data_steps: 20000, epochs: 50}
risk: {data_steps: 30000, epochs: 30, epinet_epochs: 20, hazard_k: 5, query_prob: 0.03}
thresholds:
  episodes: 200
  rule: success
  random_matches: risk_hazard
  grids:
    entropy: auto
    risk: auto
    risk_hazard: auto
replicates: {count: 3, mode: rotation}
evaluation:
  episodes: 1000
  handovers:
    h3: {rule: steps, steps: 3}
    safe: {rule: until_safe, release_fraction: 0.5, agree_steps: 2, max_steps: 8}
  handover_methods: [entropy, risk_hazard]
report: {bootstrap: 2000}
