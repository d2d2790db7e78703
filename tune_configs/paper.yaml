# The paper's study (Paintsil & Greenfield), at the paper's scale: 5 ensemble members and the
# base and unregularised agents at 300k env steps each, an epinet fitted on 50k steps for 100
# epochs (Adam 1e-3, batch 256), 1000 test episodes per method, tau grids around the paper's
# 0.49 (ensemble) and 0.23 (epinet), kept to 0.2-0.4 queries per episode (paper 3.3).
# On this 2-core machine the training stage alone takes about an hour (see README).
study: paper
storage: results
methods: [random, ensemble, epinet, entropy, ensemble_logprob]
seeds: {epinet_data: 100000, validation: 500000, test: 1000000}
train:
  members: 5
  env_steps: 300000
  seed: 0
  gru_reset_prob: 0.05          # paper 3.2: GRU reset at 5% of steps
  random_start_dir_prob: 0.1    # paper 3.2: random start direction in 10% of episodes
  max_seq_len: 8
  num_envs_per_env_runner: 32
  checkpoint_every: 20
  compute_dtype: auto           # bf16 matmuls on AMX/AVX512-BF16 CPUs (fp32 GRU state), else fp32
  ppo:
    lr: 5.0e-4
    lr_final: 5.0e-5            # "a learning rate scheduler" (paper 3.2): linear decay
    entropy_coeff: 0.12          # decays to 0; measured against 0.03-0.08 in benchmarks/sweeps/learning.yaml
    entropy_coeff_final: 0.0
    num_epochs: 4
    train_batch_size: 2048
    minibatch_size: 256
epinet: {data_steps: 50000, epochs: 100, batch_size: 256, learning_rate: 1.0e-3}
estimators:
  epinet: {n_index_samples: 10}   # paper 3.5: M = 10 index samples
thresholds:
  episodes: 500
  rule: paper
  query_band: [0.2, 0.4]
  random_matches: epinet
  grids:
    # The paper's taus (0.49, 0.23) and the scales measured here on trained agents (top 2% of
    # steps: ensemble ~15-30, entropy ~1.0): wide, log-spaced.
    ensemble: [0.1, 0.25, 0.49, 1.0, 2.0, 4.0, 6.0, 8.0, 10.0, 12.0, 15.0, 18.0, 22.0, 27.0, 33.0, 40.0, 50.0]
    ensemble_logprob: [0.1, 0.25, 0.49, 1.0, 2.0, 4.0, 6.0, 8.0, 10.0, 12.0, 15.0, 18.0, 22.0, 27.0, 33.0, 40.0, 50.0]
    epinet: [0.005, 0.01, 0.02, 0.03, 0.05, 0.07, 0.1, 0.15, 0.2, 0.23, 0.26, 0.3, 0.35, 0.5, 0.75]
    entropy: [0.5, 0.7, 0.8, 0.9, 0.95, 0.98, 1.0, 1.02, 1.04, 1.06, 1.08]
evaluation: {episodes: 1000, oracle: astar, handover_reset: true, handover_steps: 1}
report: {bootstrap: 2000}
