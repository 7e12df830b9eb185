"""Reading a results.json for the report: which methods, backends and protocols it holds, and their runs."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any


def methods(results: dict[str, Any]) -> list[str]:
    """The plan's methods that have at least one run, in the plan's order."""
    present = {m for by_protocol in results["runs"].values() for by_method in by_protocol.values() for m in by_method}
    return [m for m in results["plan"]["methods"] if m in present]


def backends(results: dict[str, Any]) -> list[str]:
    return [b for b in ("full_sim", "world_model") if b in results["runs"]]


def protocols(results: dict[str, Any], family: str) -> list[dict[str, Any]]:
    return [p for p in results["protocols"] if p["family"] == family]


def protocol(results: dict[str, Any], name: str) -> dict[str, Any] | None:
    return next((p for p in results["protocols"] if p["name"] == name), None)


def run(results: dict[str, Any], backend: str, protocol: str, method: str) -> dict[str, Any] | None:
    return results["runs"].get(backend, {}).get(protocol, {}).get(method)


def summary(results: dict[str, Any], backend: str, protocol: str, method: str, key: str) -> Any:
    found = run(results, backend, protocol, method)
    return None if found is None else found["summary"].get(key)


def summary_cells(results: dict[str, Any], backend: str, protocol: str, methods: list[str],
                  cell: Callable[[dict[str, Any]], str]) -> list[str]:  # fmt: skip
    """One table cell per method, `cell` of its run's summary ("–" where the method did not run)."""
    runs = (run(results, backend, protocol, m) for m in methods)
    return ["–" if r is None else cell(r["summary"]) for r in runs]


def episodes(results: dict[str, Any], backend: str, family: str, extension: bool = False) -> int | None:
    """Episodes per run of a (backend, protocol family) in the plan; `extension`: of our harder variants."""
    counts = results["plan"]["episodes"]
    if extension and f"{backend}/extension" in counts:
        return counts[f"{backend}/extension"]
    return counts.get(f"{backend}/{family}")
