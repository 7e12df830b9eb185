"""`just bench`'s table: one row per figure with its target, printed by section and written to bench.json."""

from __future__ import annotations

import json
import re
import statistics
from dataclasses import asdict, dataclass
from datetime import UTC, datetime
from pathlib import Path

from kurl_msgs.provenance import machine_description, source_revision


@dataclass
class Row:
    section: str
    name: str
    value: float | None
    unit: str
    target: str = ""
    note: str = ""
    passed: bool | None = None  # for targets that are not a bound on the value (set by the row's maker)

    def met(self) -> str:
        """'yes'/'no' against a target of the form '>= X' or '<= X' (or `passed`); '' when there is none."""
        if self.passed is not None:
            return "yes" if self.passed else "no"
        m = re.match(r"^(>=|<=)\s*([0-9.e+-]+)", self.target)
        if not m or self.value is None:
            return ""
        bound = float(m.group(2))
        return "yes" if (self.value >= bound if m.group(1) == ">=" else self.value <= bound) else "no"


def median(xs: list[float]) -> float:
    return float(statistics.median(xs))


def print_table(rows: list[Row]) -> None:
    width = max(len(r.name) for r in rows)
    section = None
    for r in rows:
        if r.section != section:
            section = r.section
            print(f"\n{section}")
        value = "-" if r.value is None else (f"{r.value:,.0f}" if abs(r.value) >= 100 else f"{r.value:.3g}")
        met = r.met()
        print(f"  {r.name:<{width}}  {value:>12} {r.unit:<8} {r.target:<12} {met:<4} {r.note}")


def write_json(rows: list[Row], path: Path, quick: bool) -> None:
    """bench.json: when and from which revision it was measured, on what machine, whether the run was quick, and
    every row with its verdict."""
    path.parent.mkdir(parents=True, exist_ok=True)
    rows_json = [asdict(r) | {"met": r.met()} for r in rows]
    created = datetime.now(UTC).isoformat(timespec="seconds")
    revision = source_revision(short=True, dirty_paths=(".",))
    path.write_text(json.dumps({"created": created, "revision": revision, "machine": machine_description(), "quick": quick,
                                "rows": rows_json}, indent=2) + "\n")  # fmt: skip
