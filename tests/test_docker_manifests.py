"""The cluster manifests: token authentication everywhere, no open dashboard, shared storage."""

from __future__ import annotations

from pathlib import Path

import yaml

DOCKER = Path(__file__).resolve().parents[1] / "docker"


def containers(node: object) -> list[dict]:
    """Every container spec anywhere in a manifest."""
    found = []
    if isinstance(node, dict):
        found += [c for c in node.get("containers", []) if isinstance(c, dict)]
        for value in node.values():
            found += containers(value)
    elif isinstance(node, list):
        for value in node:
            found += containers(value)
    return found


def test_every_kuberay_container_authenticates_and_only_the_cluster_reaches_it():
    docs = list(yaml.safe_load_all((DOCKER / "kuberay-rayjob.yaml").read_text()))
    kinds = {d["kind"]: d for d in docs}
    assert set(kinds) == {"RayJob", "NetworkPolicy"}
    found = containers(kinds["RayJob"])
    assert {c["name"] for c in found} == {"ray-head", "ray-worker", "ray-job-submitter"}
    for c in found:
        env = {e["name"]: e for e in c.get("env", [])}
        assert env["RAY_AUTH_MODE"]["value"] == "token", c["name"]
        assert env["RAY_AUTH_TOKEN"]["valueFrom"]["secretKeyRef"]["name"] == "hilq-ray-auth"
    policy = kinds["NetworkPolicy"]["spec"]
    label = policy["podSelector"]["matchLabels"]
    assert policy["ingress"] == [{"from": [{"podSelector": {"matchLabels": label}}]}]
    spec = kinds["RayJob"]["spec"]
    templates = [
        spec["submitterPodTemplate"],
        spec["rayClusterSpec"]["headGroupSpec"]["template"],
        *(g["template"] for g in spec["rayClusterSpec"]["workerGroupSpecs"]),
    ]
    assert all(t["metadata"]["labels"] == label for t in templates)


def test_the_launcher_keeps_the_dashboard_on_localhost_with_a_token():
    cfg = yaml.safe_load((DOCKER / "ray-cluster.yaml").read_text())
    (head,) = cfg["head_start_ray_commands"]
    assert "--dashboard-host=127.0.0.1" in head and "0.0.0.0" not in head
    assert "-e RAY_AUTH_MODE=token" in cfg["docker"]["run_options"]
    assert "~/.ray/auth_token" in cfg["file_mounts"]
