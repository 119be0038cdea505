"""Deployment descriptions of the stack: Kubernetes manifests and Docker Swarm stacks."""
