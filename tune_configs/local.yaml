# The quick-start default: the paper's pipeline, reduced so that the whole study finishes in
# about 45 minutes on a 2-core laptop with AMX (bf16), 60-70 without (both measured with the
# reference learner; the fast learner, the default since, trained a pair in 15 minutes where
# the reference took 23 on a 2-core AMD EPYC without bf16: README "Training speed"). Reduced
# against paper.yaml:
#   - 2 ensemble members instead of 5 (the fewest an ensemble can have), so that the six
#     agents (base, 2 members, 3 unregularised: one per replicate for Table 2) train as three
#     pairs of parallel trials, each at the paper's 300k env steps (15-37 minutes a pair at
#     140-285 env steps/s per trial): an agent trained on half the budget does not reach the
#     learning target (README);
#   - 3 replicates by rotation: each of the three regularised agents acts once, the other two
#     are its ensemble (K = 2), at no extra training;
#   - the epinet's data: 20k steps instead of 50k, 50 epochs instead of 100;
#   - 200 validation episodes per tau, auto tau grids, the `lcb` rule (the paper's band, ranked
#     by the lower 95% bound of querying accuracy: ~60 queries per tau are few); 1000 test
#     episodes as in the paper.
# Everything else (network, regularisation, metrics) is the paper's.
study: local
storage: results
methods: [random, ensemble, epinet, entropy]
# Test seeds: a confirmatory range that no method, rule or config was chosen on (README
# "Development and confirmation"); 1000000-1004999 were looked at while HILQ was developed.
seeds: {epinet_data: 100000, validation: 500000, test: 3000000, test_role: confirmatory}
train:
  members: 2
  unregularized: 3              # Table 2 per replicate (each of the 3 has its own)
  env_steps: 300000
  max_seq_len: 8
  num_envs_per_env_runner: 32
  checkpoint_every: 20
  compute_dtype: auto           # bf16 matmuls where the CPU has AMX/AVX512-BF16 (~1.5x faster), else fp32
  ppo:
    lr: 5.0e-4
    lr_final: 5.0e-5
    entropy_coeff: 0.12          # decays to 0; measured against 0.03-0.08 in benchmarks/sweeps/learning.yaml
    entropy_coeff_final: 0.0
    num_epochs: 4
    minibatch_size: 256
epinet: {data_steps: 20000, epochs: 50}
thresholds:
  episodes: 200
  rule: lcb
  random_matches: epinet
  # Score scales move with the agents (and K): the paper's 0.49 (ensemble) was 2-3 on one set
  # of agents trained here and 6-8 on the next. `auto` runs a pilot (agent alone) on the same
  # validation episodes and spans the 0.2-0.4 queries/episode band from those scores.
  grids: {ensemble: auto, epinet: auto, entropy: auto}
replicates: {count: 3, mode: rotation, ensemble_with_actor: true}
evaluation: {episodes: 1000}
report: {bootstrap: 2000}
