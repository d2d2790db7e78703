# Asking that pays off (issue 12), at local scale: local.yaml's agents, replicates and budgets,
# plus the methods that learn or re-train what to ask about and two more hand-over rules:
#   - epinet_ref / epinet_mean: the epinet as DeepMind's ENN library trains it (both epinets on
#     the GRU features, the prior scaled to the target's spread, indices shared per batch), its
#     spread over M = 32 indices and its mean prediction;
#   - risk / risk_hazard / risk_epinet: a classifier of the agent's mistakes on in-loop data
#     (intended action not optimal; the episode ends in lava or on the ball within 5 steps;
#     the first with an epinet on top);
#   - help_value: the expected gain of asking now, learned from hindsight replays of the agent's
#     own episodes (each step replayed with the expert in control: rescue or harm);
#   - hand-over `h3` (the expert acts 3 steps) and `safe` (until the score is down to half of
#     tau, or the agent agreed with the expert twice in a row, at most 8 steps), for entropy,
#     the two risk scores and help_value;
#   - the ceiling of asking: every step of each acting agent's 1000 test episodes replayed with
#     help (`hindsight`), and the cost-aware net return in the payoff table.
# The train section is local.yaml's, so a local study's trained agents can be reused: copy its
# train/ folder into this study's folder before the first run (README).
study: payoff
storage: results
methods: [random, ensemble, epinet, entropy, epinet_ref, epinet_mean, risk, risk_hazard, risk_epinet, help_value]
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
help: {data_steps: 20000, epochs: 30}
thresholds:
  episodes: 200
  rule: lcb
  random_matches: epinet
  grids:
    ensemble: auto
    epinet: auto
    entropy: auto
    epinet_ref: auto
    epinet_mean: auto
    risk: auto
    risk_hazard: auto
    risk_epinet: auto
    help_value: auto
replicates: {count: 3, mode: rotation}
evaluation:
  episodes: 1000
  handovers:
    h3: {rule: steps, steps: 3}
    safe: {rule: until_safe, release_fraction: 0.5, agree_steps: 2, max_steps: 8}
  handover_methods: [entropy, risk, risk_hazard, help_value]
hindsight: {episodes: 1000}
report: {bootstrap: 2000}
