"""Reading a results.json for the report: which methods, backends and protocols it holds, and their runs."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from policy_export.evaluation.protocols import LIMIT


def methods(results: dict[str, Any]) -> list[str]:
    """The plan's methods that have at least one run, in the plan's order."""
    present = {m for by_protocol in results["runs"].values() for by_method in by_protocol.values() for m in by_method}
    return [m for m in results["plan"]["methods"] if m in present]


def rows(results: dict[str, Any]) -> list[str]:
    """The methods, then the limit where it ran: the rows (or columns) of a table of figures. Never the list of
    methods that are compared, tested or ranked: that is `methods`."""
    return methods(results) + ([LIMIT] if any(results.get("limit", {}).values()) else [])


def backends(results: dict[str, Any]) -> list[str]:
    return [b for b in ("full_sim", "world_model") if b in results["runs"] or b in results.get("limit", {})]


def protocols(results: dict[str, Any], family: str, distractors: bool = True) -> list[dict[str, Any]]:
    """The protocols of a family; `distractors=False`: without those with other vehicles (the paper's grid)."""
    return [p for p in results["protocols"] if p["family"] == family and (distractors or not p.get("distractors"))]


def protocol(results: dict[str, Any], name: str) -> dict[str, Any] | None:
    return next((p for p in results["protocols"] if p["name"] == name), None)


def run(results: dict[str, Any], backend: str, protocol: str, method: str) -> dict[str, Any] | None:
    """A method's run, or the limit's (LIMIT)."""
    if method == LIMIT:
        return results.get("limit", {}).get(backend, {}).get(protocol)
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
