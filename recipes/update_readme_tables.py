"""Copy Table I (mean ± std over seeds) and the per-method summary beside the paper into README.

    python recipes/update_readme_tables.py      # after recipes/paper_table.py has written them

Reads ``docs/results/table1.md`` and ``docs/results/table1_vs_paper.md`` (both written by
``recipes/paper_table.py``) and replaces what README holds between ``<!-- table1:begin -->`` and
``<!-- table1:end -->``, so the README's tables are the generated ones, not hand copies.
"""
from __future__ import annotations

import argparse
from pathlib import Path

BEGIN, END = "<!-- table1:begin -->", "<!-- table1:end -->"
ROOT = Path(__file__).resolve().parent.parent


def readme_block(table_md: str, comparison_md: str) -> str:
    """The README block: Table I's Markdown table, legend and seeds line (without the list of
    commits), then the summary table of the paper comparison (its last table).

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
    if len(paragraphs) < 2 or not paragraphs[0].startswith("|"):
        raise ValueError("table1.md must start with the Markdown table and its legend")
    tables = [p for p in comparison_md.strip().split("\n\n") if p.startswith("| Method |")]
    if not tables:
        raise ValueError("table1_vs_paper.md has no per-method summary table")
    seeds = [line for line in table_md.splitlines() if line.startswith("Seeds per method")]
    return "\n\n".join([paragraphs[0], paragraphs[1], *seeds,
                        "Beside the paper's Table I (`docs/results/table1_vs_paper.md` has every "
                        "entry):", tables[-1]])


def update_readme(readme: Path, table_md: Path, comparison_md: Path) -> None:
    """Replace the text between the markers of ``readme`` by :func:`readme_block`."""
    text = readme.read_text()
    if text.count(BEGIN) != 1 or text.count(END) != 1 or text.index(BEGIN) > text.index(END):
        raise ValueError(f"{readme} must hold one {BEGIN} and, after it, one {END}")
    block = readme_block(table_md.read_text(), comparison_md.read_text())
    head, rest = text.split(BEGIN)
    _, tail = rest.split(END)
    readme.write_text(f"{head}{BEGIN}\n{block}\n{END}{tail}")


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
