# CI scale: the whole pipeline (real Ray, RLlib, Tune, JAX, Parquet) in about two minutes.
# Budgets are tiny, so the agents barely learn: this checks the plumbing, not the science.
study: smoke
storage: results
# epinet_mean is epinet_ref's artefact scored by its mean: tests/estimators cover it.
methods: [random, ensemble, epinet, entropy, epinet_ref, risk, risk_epinet, help_value]
seeds: {epinet_data: 100000, risk_data: 200000, validation: 500000, test: 1000000, test_role: development}
train:
  members: 2
  env_steps: 512
  num_envs_per_env_runner: 8
  checkpoint_every: 1
  ppo: {train_batch_size: 256, minibatch_size: 128, num_epochs: 1}
epinet: {data_steps: 1000, epochs: 5}
epinet_ref: {data_steps: 1000, epochs: 5}
risk: {data_steps: 1000, epochs: 3, epinet_epochs: 2, batch_size: 128}
help: {data_steps: 300, epochs: 3, batch_size: 64}
thresholds:
  episodes: 10
  rule: budget          # always selects a tau, whatever the (untrained) score scale
  target_queries: 0.3
  grids:
    ensemble: [0.0001, 0.001]
    epinet: [0.01, 0.1]
    entropy: auto       # from a pilot run (agent alone) on the same validation episodes
    epinet_ref: auto
    risk: auto
    risk_epinet: auto
    help_value: auto
# Two replicates by rotation (replicate 1 acts with member_0, its ensemble is base + member_1),
# and the ensemble with the acting agent among its members as its own arm.
replicates: {count: 2, ensemble_with_actor: true}
# The learned risk score also runs under an until-safe hand-over (arm `risk+safe`).
evaluation:
  episodes: 20
  shard_episodes: 10
  batch_size: 10
  handovers: {safe: {rule: until_safe, release_fraction: 0.5, agree_steps: 2, max_steps: 6}}
  handover_methods: [risk]
# The ceiling of asking: every step of each acting agent's first 10 test episodes replayed
# with the expert in control.
hindsight: {episodes: 10}
report: {bootstrap: 200}
