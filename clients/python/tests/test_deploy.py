"""The deployment manifests parse and fit together (no Docker engine runs on the build
machines, so they cannot be brought up there): the compose files and Kubernetes
manifests are valid YAML, every node is pointed at PostgreSQL with the flags `placedb
serve` knows, and the load balancer routes to the service the cluster names."""
from pathlib import Path
import re
import subprocess

import yaml

from conftest import REPO, binary

DEPLOY = REPO / "deploy"


def load_all(path: Path):
    with open(path) as f:
        return [d for d in yaml.safe_load_all(f) if d is not None]


def test_compose_cluster_runs_nodes_on_postgres_behind_the_balancer():
    (c,) = load_all(DEPLOY / "compose-cluster.yaml")
    assert set(c["services"]) == {"postgres", "placedb", "lb"}
    node = c["services"]["placedb"]
    assert node["depends_on"]["postgres"]["condition"] == "service_healthy"
    assert node["environment"]["PLACEDB_STORE"].startswith("postgres://")
    assert (DEPLOY / node["build"]["dockerfile"].removeprefix("deploy/")).is_file()
    conf = (DEPLOY / "nginx-cluster.conf").read_text()
    assert "server placedb:50051" in conf and "server placedb:8080" in conf
    assert "./nginx-cluster.conf:/etc/nginx/nginx.conf:ro" in c["services"]["lb"]["volumes"]


def test_single_node_compose_and_k8s_manifests_parse():
    (c,) = load_all(DEPLOY / "compose.yaml")
    assert c["services"]
    kinds = {d["kind"] for f in (DEPLOY / "k8s").glob("*.yaml") for d in load_all(f)}
    assert {"Deployment", "StatefulSet", "Service"} <= kinds


def test_every_placedb_environment_variable_in_the_manifests_is_one_serve_knows():
    text = "".join(p.read_text() for p in [DEPLOY / "compose.yaml", DEPLOY / "compose-cluster.yaml", *(DEPLOY / "k8s").glob("*.yaml")])
    used = set(re.findall(r"\b(PLACEDB_[A-Z_]+)\b", text)) - {"PLACEDB_PG_PASSWORD"}
    help_text = subprocess.run([str(binary()), "serve", "--help"], capture_output=True, text=True, check=True).stdout
    unknown = sorted(v for v in used if v not in help_text)
    assert not unknown, f"not in `placedb serve --help`: {unknown}"
