"""The PPO-GRU agent: its RLlib module and a plain batched inference wrapper."""
