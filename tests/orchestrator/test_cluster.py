"""A real multi-node Ray cluster: a smoke study with --address, and a worker node lost mid-run."""

from __future__ import annotations

import re
import shutil
import tempfile
import threading
import time
from pathlib import Path

import pytest
import yaml

from core import results
from orchestrator.paths import StudyPaths
from tests.orchestrator.helpers import copy_study, paper_methods_smoke, start_hilq

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture
def cluster(monkeypatch):
    """A head and two worker nodes on this machine (Ray's own test cluster), 1 CPU each."""
    from ray.cluster_utils import Cluster

    # A private Ray temp root (short: Ray's socket paths), so that nothing touches /tmp/ray,
    # which another Ray on this machine may use.
    temp = tempfile.mkdtemp(prefix="hilq-rc-")
    monkeypatch.setenv("RAY_TMPDIR", temp)
    store = 200 * 1024 * 1024
    c = Cluster(initialize_head=True, head_node_args={"num_cpus": 1, "object_store_memory": store})
    workers = [c.add_node(num_cpus=1, object_store_memory=store) for _ in range(2)]
    c.wait_for_nodes()
    try:
        yield c, workers
    finally:
        c.shutdown()
        shutil.rmtree(temp, ignore_errors=True)


def lose_a_worker_node_mid_evaluation(cluster, tmp_path, *extra: str) -> None:
    """`hilq run` of the paper's methods (`extra` arguments) on the cluster, one of whose
    worker nodes is lost while it runs evaluation actors: the study still finishes, each test
    episode written once, the rest of the shards run elsewhere."""
    c, workers = cluster
    config = paper_methods_smoke(tmp_path)
    args = ["run", config, "--address", c.address, "--storage", str(tmp_path), *extra]
    paths = StudyPaths(tmp_path / "smoke")
    earlier = set(paths.logs.glob("run-*.log"))  # the copied study's own runs
    proc = start_hilq(*args)
    lines: list[str] = []
    reader = threading.Thread(target=lambda: lines.extend(proc.stdout), daemon=True)
    reader.start()

    def shard_lines() -> str:  # each shard's line (its node) is in this run's log
        return "".join(p.read_text() for p in set(paths.logs.glob("run-*.log")) - earlier)

    by_id = {w.node_id[:8]: w for w in workers}
    deadline, killed = time.time() + 600, None
    while proc.poll() is None and time.time() < deadline:
        seen = re.findall(r"successes \(node ([0-9a-f]+)\)", shard_lines())
        busy = [n for n in seen if n in by_id]
        if busy:  # a worker node that runs evaluation actors: lose it mid-run, like a dead VM
            killed = busy[0]
            c.remove_node(by_id[killed], allow_graceful=False)
            break
        time.sleep(0.2)
    else:
        pytest.fail("no evaluation shard ran on a worker node:\n" + "".join(lines[-50:]))
    proc.wait(timeout=600)
    reader.join(timeout=10)
    out = "".join(lines)
    assert proc.returncode == 0, out[-4000:]
    nodes = re.findall(r"successes \(node ([0-9a-f]+)\)", shard_lines())
    assert len(set(nodes)) >= 2, nodes  # the evaluation actors ran on more than one node
    after = nodes[nodes.index(killed) + 1 :]
    assert after and killed not in after[-1:], nodes  # the rest ran elsewhere
    n = yaml.safe_load((ROOT / "tune_configs" / "smoke.yaml").read_text())["evaluation"]["episodes"]
    episodes = results.read_dataset(paths.test_data, "episodes").to_pandas()
    assert not episodes[["arm", "episode_id"]].duplicated().any()
    assert (episodes.groupby("arm").size() == n).all()
    steps = results.read_dataset(paths.test_data, "steps")
    results.check_episodes_match_steps(steps, results.read_dataset(paths.test_data, "episodes"))


@pytest.mark.study  # a 3-node Ray cluster (~60 s)
def test_a_study_on_three_nodes_survives_losing_a_worker_node(smoke_study, cluster, tmp_path):
    """The session's smoke study, its thresholds and evaluation rerun on the cluster (the
    paper's methods: `--rerun-from fit` keeps its trained agents and epinet files)."""
    copy_study(smoke_study, tmp_path)
    lose_a_worker_node_mid_evaluation(cluster, tmp_path, "--rerun-from", "fit")


@pytest.mark.slow
def test_a_study_from_scratch_on_three_nodes_survives_losing_a_worker_node(cluster, tmp_path):
    """Every stage on the cluster, training included (slow: a study of its own)."""
    lose_a_worker_node_mid_evaluation(cluster, tmp_path)
