"""Rebuild the report of `just eval` from its results.json, without rerunning the experiments.

python -m policy_export.report [reports/results.json] [--out reports/] [--rederive]
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from kurl_msgs.paths import REPORTS_DIR
from policy_export.evaluation.results import dumps_compact, rederive_statistics
from policy_export.report.document import write_report


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m policy_export.report", description=__doc__.split("\n\n")[0])
    p.add_argument("results", nargs="?", type=Path, default=REPORTS_DIR / "results.json")
    p.add_argument(
        "--out", type=Path, default=None, help="folder for the figures and the markdown (default: beside results.json)"
    )
    p.add_argument("--rederive", action="store_true",
                   help="work out the statistics (tests, gap, checks) again from the runs with this code, and write "
                        "the new results.json beside the report")  # fmt: skip
    args = p.parse_args(argv)
    results = json.loads(args.results.read_text())
    if args.rederive:
        results = rederive_statistics(results)
        path = (args.out or args.results.parent) / "results.json"
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(dumps_compact(results) + "\n")
        print(f"wrote {path}")
    print(f"wrote {write_report(results, args.out or args.results.parent)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
