"""Retrieval review cores: descriptor and retrieval readers, exact top-k, metrics, the service."""
