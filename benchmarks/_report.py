"""Where the benchmarks put their results: NAME.json (everything) and NAME.md (the table)."""
from __future__ import annotations

import json
import os


def markdown_table(columns: list[str], rows: list[list[str]]) -> str:
    """The lines of a markdown table."""
    return "\n".join(["| " + " | ".join(columns) + " |", "|" + "---|" * len(columns)]
                     + ["| " + " | ".join(map(str, r)) + " |" for r in rows])


def write_report(out_dir: str, name: str, result: dict, title: str, table: str) -> None:
    os.makedirs(out_dir, exist_ok=True)
    with open(os.path.join(out_dir, f"{name}.json"), "w") as f:
        json.dump(result, f, indent=1)
    with open(os.path.join(out_dir, f"{name}.md"), "w") as f:
        f.write(f"# {title}\n\n{table}\n")
