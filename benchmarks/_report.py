"""Where the benchmarks put their results: NAME.json (everything) and NAME.md (the table)."""
from __future__ import annotations

import json
import os


def schedule_text(config: dict) -> str:
    """A row's loops as run (its ``config``): outer x inner, views, crops, and the options that were on."""
    per_loop = lambda v: "/".join(map(str, v)) if isinstance(v, (list, tuple)) else str(v)  # noqa: E731
    size = lambda wh: "x".join(map(str, wh))  # noqa: E731
    return (f"{config['outer_loops']} x {per_loop(config['inner_loops'])}, {per_loop(config['views'])} views, "
            + (f"{size(config['early_crop_size'])} then " if config.get("early_crop_size") else "")
            + size(config["crop_size"])
            + (f", first {config['coarse_loops']} by DIS" if config.get("coarse_loops") else "")
            + (f", stop {config['stop_mm']:g} mm" if config.get("stop_mm") else "")
            + (f", skip {config['skip_mm']:g} mm" if config.get("skip_mm") else "")
            + (f", skip {100 * config['skip_fraction']:g} % of the diameter" if config.get("skip_fraction") else ""))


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
