# HILQ cluster image: the official Ray image at the pinned Ray version, plus the project.
# GPU variant: FROM rayproject/ray:2.61.0-py311-gpu (torch then resolves to a CUDA build).
FROM rayproject/ray:2.61.0-py311-cpu

WORKDIR /home/ray/hilq

# Dependencies first (cached while only the source changes): the exact versions of the lock.
COPY --chown=ray:users requirements.lock pyproject.toml README.md ./
RUN pip install --no-cache-dir -c requirements.lock \
        "ray[tune,rllib]==2.61.0" "gymnasium==1.2.2" "minigrid==3.2.0" \
        "jax==0.10.2" "jaxlib==0.10.2" "dm-haiku==0.0.17" "optax==0.2.9" \
        pyarrow pandas pydantic pyyaml matplotlib \
    && pip install --no-cache-dir --index-url https://download.pytorch.org/whl/cpu "torch==2.13.0"

# Then the source.
COPY --chown=ray:users envs ./envs
COPY --chown=ray:users agents ./agents
COPY --chown=ray:users estimators ./estimators
COPY --chown=ray:users orchestrator ./orchestrator
COPY --chown=ray:users tune_configs ./tune_configs
RUN pip install --no-cache-dir --no-deps -e .

ENV RAY_USAGE_STATS_ENABLED=0
ENTRYPOINT []
CMD ["hilq", "--help"]
