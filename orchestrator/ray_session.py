"""Start or join Ray the HILQ way: an embedded private instance locally, `address` on a cluster."""

from __future__ import annotations

import contextlib
import os
import shutil
import tempfile
from collections.abc import Iterator

# Cap the object store: the default (30% of RAM) leaves too little for torch and JAX here.
DEFAULT_OBJECT_STORE_BYTES = 1 << 30


@contextlib.contextmanager
def ray_session(
    address: str | None = None,
    num_cpus: int | None = None,
    object_store_memory: int = DEFAULT_OBJECT_STORE_BYTES,
) -> Iterator[None]:
    """`ray.init` for the duration of the block; never attaches to a Ray it was not told to.

    Locally (`address` None) it starts an embedded Ray with its own short-lived temp dir (short:
    Ray's unix socket paths must stay under 108 characters); on a cluster it connects to
    `address` ("auto" or host:port) and leaves the cluster running.
    """
    import ray

    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
    if ray.is_initialized():
        raise RuntimeError("Ray is already initialised in this process; HILQ starts its own")
    temp_dir = None
    if address is None:
        temp_dir = tempfile.mkdtemp(prefix="hilq-ray-")
        ray.init(
            address="local",
            num_cpus=num_cpus or os.cpu_count(),
            object_store_memory=object_store_memory,
            include_dashboard=False,
            _temp_dir=temp_dir,
            log_to_driver=True,
        )
    else:
        ray.init(address=address)
    try:
        yield
    finally:
        ray.shutdown()
        if temp_dir is not None:
            shutil.rmtree(temp_dir, ignore_errors=True)
