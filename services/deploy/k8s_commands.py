"""`vlnav k8s manifests`: Kubernetes manifests of the cluster, from the stack description (services/deploy/k8s.py)."""

from __future__ import annotations

import typer

from vlnav.common.cli import Command, Invocation
from vlnav.services.deploy.k8s import K8sConfig


def manifests(cfg: K8sConfig, inv: Invocation) -> None:
    """Write one YAML file per object into --out, then say how to apply them."""
    from vlnav.services.deploy.k8s import write

    paths = write(cfg)
    typer.echo(f"wrote {len(paths)} manifests to {cfg.out}: kubectl apply -f {cfg.out}")


COMMANDS = (Command("manifests", K8sConfig, manifests, group="k8s", bus=False, log_level="warning", service="k8s"),)
