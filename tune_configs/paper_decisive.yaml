# paper.yaml, decided by the study itself (issue 38's paper-scale run): the 6 replicates by
# rotation first (base and 5 members take turns, K = 5), then 2 more a round, each acting with
# a newly trained regularised agent whose ensemble is the 5 agents trained just before it, up
# to 12 replicates; Table 2 stays on the first 3 replicates' unregularised agents
# (train.unregularized 3 is not the first round's 6, so later rounds train none). Every look
# spends part of the family's 5% (the report's "The looks" section). The study's name is
# paper.yaml's: it continues a finished paper study copied to results/paper_decisive/paper
# (`--rerun-from thresholds` keeps its agents and fits), or runs from scratch.
study: paper
storage: results/paper_decisive
methods: [random, ensemble, epinet, entropy]
# Test seeds: a confirmatory range that no method, rule or config was chosen on (README
# "Development and confirmation"); 1000000-1004999 were looked at while HILQ was developed.
seeds: {epinet_data: 100000, validation: 500000, test: 3000000, test_role: confirmatory}
train:
  members: 5
  unregularized: 3              # Table 2: replicates 0-2 each have their own unregularised agent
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
  episodes: 500                 # ~150 queries per tau at 0.3 queries per episode
  rule: paper
  query_band: [0.2, 0.4]
  random_matches: epinet
  grids: {ensemble: auto, epinet: auto, entropy: auto}
replicates:
  mode: rotation
  ensemble_with_actor: true
  until_decided: {start: 6, step: 2, max: 12}
evaluation: {episodes: 1000, oracle: astar, handover_reset: true, handover_steps: 1}
report: {bootstrap: 2000}
