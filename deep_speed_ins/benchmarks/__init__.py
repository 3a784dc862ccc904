"""Micro-benchmarks of the core modules (each exposes ``run() -> dict[str, float]``)."""

from __future__ import annotations

__all__: list[str] = []
