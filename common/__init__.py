"""Shared pieces of vlnav: task definition, wire messages, key expressions, the zenoh bus."""

__version__ = "0.1.0"
