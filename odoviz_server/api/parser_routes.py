"""What the server can read: the registered parsers with their defaults."""

from __future__ import annotations

from dataclasses import asdict
from typing import Any

from fastapi import APIRouter

from odoviz_server.api.deps import RegistryDep

router = APIRouter(prefix="/api/parsers", tags=["parsers"])


@router.get("")
def list_parsers(registry: RegistryDep) -> list[dict[str, Any]]:
    """Every parser's :class:`ParserInfo` (name, dataset, default conf, offsets, sampling, plugin), by name."""
    return [_info(registry, name) for name in sorted(registry.parsers)]


@router.get("/{name}")
def get_parser(registry: RegistryDep, name: str) -> dict[str, Any]:
    """One parser's info; 422 listing the known ones when ``name`` is not registered."""
    registry.parser(name)
    return _info(registry, name)


def _info(registry: RegistryDep, name: str) -> dict[str, Any]:
    return asdict(registry.parsers[name].info(registry.parser_plugin(name)))
