"""Markdown shared by every table dbff writes (``table1.md``, ``table2.md``, ``ablation.md``,
``clusters.md``): one pipe table per call, so they all render the same."""

from __future__ import annotations

from collections.abc import Sequence


def md_table(header: Sequence[str], rows: Sequence[Sequence[str]]) -> str:
    """A GitHub-flavoured pipe table: the header, a rule, one line per row (cells as given)."""
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    return "\n".join(lines)
