"""Copy Table I (mean ± std over seeds) and the per-method summary beside the paper into README.

    python recipes/update_readme_tables.py      # after recipes/paper_table.py has written them

Reads ``docs/results/table1.md`` and ``docs/results/table1_vs_paper.md`` (both written by
``recipes/paper_table.py``) and replaces what README holds between ``<!-- table1:begin -->`` and
``<!-- table1:end -->``, so the README's tables are the generated ones, not hand copies.
"""
from __future__ import annotations

import argparse
import os
from pathlib import Path

BEGIN, END = "<!-- table1:begin -->", "<!-- table1:end -->"
ROOT = Path(__file__).resolve().parent.parent


def readme_block(table_md: str, comparison_md: str,
                 comparison_name: str = "docs/results/table1_vs_paper.md") -> str:
    """The README block: Table I's Markdown table, legend, seeds line and rows not run (without
    the list of commits), then the summary table of the paper comparison (its last table;
    ``comparison_name``: the file it is pointed to by).

    Examples:
        >>> table = ("| Task | R |\\n|---|---:|\\n| A | 1 |\\n\\nR: reward.\\n\\n3 rows; commits: x."
        ...          "\\nSeeds per method: A: M 0, 10.\\n")
        >>> comparison = "# h\\n\\n| a |\\n|---|\\n| 1 |\\n\\n| Method | n |\\n|---|---:|\\n| M | 2 |\\n\\nlegend\\n"
        >>> print(readme_block(table, comparison))
        | Task | R |
        |---|---:|
        | A | 1 |
        <BLANKLINE>
        R: reward.
        <BLANKLINE>
        Seeds per method: A: M 0, 10.
        <BLANKLINE>
        Beside the paper's Table I (`docs/results/table1_vs_paper.md` has every entry):
        <BLANKLINE>
        | Method | n |
        |---|---:|
        | M | 2 |
    """
    paragraphs = table_md.strip().split("\n\n")
    if len(paragraphs) < 2 or not paragraphs[0].startswith("|") or not paragraphs[1].startswith(
            "R:"):
        raise ValueError("table1.md must start with the Markdown table and its legend")
    tables = [p for p in comparison_md.strip().split("\n\n") if p.startswith("| Method |")]
    if not tables:
        raise ValueError(f"{comparison_name} has no per-method summary table")
    seeds = [line for line in table_md.splitlines() if line.startswith("Seeds per method")]
    skipped = table_md.strip().split("\nNot run:\n", 1)[1:]  # write_markdown's reasons, if any
    return "\n\n".join([paragraphs[0], paragraphs[1], *seeds,
                        *(f"Not run:\n{text.rstrip()}" for text in skipped),
                        f"Beside the paper's Table I (`{comparison_name}` has every entry):",
                        tables[-1]])


def update_readme(readme: Path, table_md: Path, comparison_md: Path) -> None:
    """Replace the text between the markers of ``readme`` by :func:`readme_block`."""
    text = readme.read_text()
    if text.count(BEGIN) != 1 or text.count(END) != 1 or text.index(BEGIN) > text.index(END):
        raise ValueError(f"{readme} must hold one {BEGIN} and, after it, one {END}")
    try:
        name = comparison_md.resolve().relative_to(readme.resolve().parent).as_posix()
    except ValueError:  # not under the README's directory
        name = str(comparison_md)
    block = readme_block(table_md.read_text(), comparison_md.read_text(), name)
    head, rest = text.split(BEGIN)
    _, tail = rest.split(END)
    temporary = readme.with_name(f".{readme.name}.tmp")
    temporary.write_text(f"{head}{BEGIN}\n{block}\n{END}{tail}")
    os.replace(temporary, readme)  # atomic: a kill never leaves half a README


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--readme", type=Path, default=ROOT / "README.md")
    parser.add_argument("--table", type=Path, default=ROOT / "docs/results/table1.md")
    parser.add_argument("--comparison", type=Path,
                        default=ROOT / "docs/results/table1_vs_paper.md")
    args = parser.parse_args()
    update_readme(args.readme, args.table, args.comparison)
    print(f"{args.readme}: Table I and the paper summary updated")


if __name__ == "__main__":
    main()
