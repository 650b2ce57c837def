"""The result files of the analyses in profiling/: a Markdown table of rows, written beside their JSON."""

from __future__ import annotations

import json
import numbers
import sys
from pathlib import Path


def _cell(value) -> str:
    return str(value) if isinstance(value, (str, numbers.Integral)) else f"{value:.4g}"


def markdown_table(rows: list[dict], keys: list[str]) -> str:
    """A Markdown table of ``rows``' ``keys``: text and integers as they are, other numbers to four significant
    digits."""
    lines = ["| " + " | ".join(keys) + " |", "|" + "---|" * len(keys)]
    for row in rows:
        lines.append("| " + " | ".join(_cell(row[k]) for k in keys) + " |")
    return "\n".join(lines)


def write(out: Path, title: str, setting: dict, payload: dict, table: str) -> None:
    """Print the setting and the table, write ``{"setting": ..., **payload}`` to ``out`` (JSON) and the title,
    setting and table to its .md twin, creating the folder."""
    print(json.dumps(setting))
    print(table)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"setting": setting, **payload}, indent=2))
    out.with_suffix(".md").write_text(f"# {title}\n\n{json.dumps(setting)}\n\n{table}\n")
    print(f"wrote {out}", file=sys.stderr)
