# The quick-start default: the paper's pipeline, reduced so that the whole study finishes in
# about 30 minutes on a 2-core laptop. What is reduced against paper.yaml:
#   - 3 ensemble members instead of 5, 150k env steps per agent instead of 300k
#     (5 agents x 150k = 750k steps, about 20 minutes at ~600 env steps/s on two cores);
#   - the epinet's data: 20k steps instead of 50k, 50 epochs instead of 100;
#   - 200 validation episodes per tau, fewer taus; 1000 test episodes as in the paper.
# Everything else (network, regularisation, selection rule, metrics) is the paper's.
study: local
storage: results
methods: [random, ensemble, epinet, entropy]
seeds: {epinet_data: 100000, validation: 500000, test: 1000000}
train:
  members: 3
  env_steps: 150000
  max_seq_len: 8
  num_envs_per_env_runner: 32
  checkpoint_every: 20
  compute_dtype: bfloat16       # bf16 matrix products (AMX/AVX512-BF16): ~1.5x faster here
  ppo:
    lr: 5.0e-4
    lr_final: 5.0e-5
    entropy_coeff: 0.03
    entropy_coeff_final: 0.0
    num_epochs: 4
    minibatch_size: 256
epinet: {data_steps: 20000, epochs: 50}
thresholds:
  episodes: 200
  rule: paper
  random_matches: epinet
  # Score scales differ from the paper's 0.49 (ensemble): measured on the agents this config
  # trains, 0.2-0.4 queries per episode lie near tau 5-8 (ensemble), 0.25-0.33 (epinet, close to
  # the paper's 0.23) and 0.9-0.95 (entropy).
  grids:
    ensemble: [4.0, 5.0, 5.5, 6.0, 6.5, 7.0, 7.5, 8.0, 9.0, 10.0, 12.0]
    epinet: [0.2, 0.23, 0.25, 0.27, 0.29, 0.31, 0.33, 0.35, 0.4]
    entropy: [0.85, 0.88, 0.9, 0.92, 0.94, 0.95, 0.97, 1.0]
evaluation: {episodes: 1000}
report: {bootstrap: 2000}
