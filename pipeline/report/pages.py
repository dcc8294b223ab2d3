"""Generated regions of the documentation pages: the text between ``<!-- NAME:begin -->`` and ``<!-- NAME:end -->``
that a generator (benchmarks/readme_table.py, suite_table.py, profile_table.py) rewrites from the committed
benchmark JSON, and that the tests compare with a fresh rendering."""

from __future__ import annotations

import argparse
from pathlib import Path


def markers(name: str) -> tuple[str, str]:
    """The begin and end markers of region `name`."""
    return f"<!-- {name}:begin -->", f"<!-- {name}:end -->"


def page_region(text: str, name: str) -> str:
    """The text between the markers of region `name` (exclusive, the newline after the begin marker dropped);
    ValueError without exactly one pair in order."""
    begin, end = markers(name)
    if text.count(begin) != 1 or text.count(end) != 1 or text.index(begin) > text.index(end):
        raise ValueError(f"expected one {begin} ... {end} region")
    return text.split(begin, 1)[1].split(end, 1)[0].removeprefix("\n")


def replace_region(text: str, name: str, body: str) -> str:
    """`text` with region `name` replaced by `body` (which should end with a newline)."""
    page_region(text, name)
    begin, end = markers(name)
    head, rest = text.split(begin, 1)
    return head + begin + "\n" + body + end + rest.split(end, 1)[1]


def generator_main(
    argv: list[str] | None,
    *,
    description: str,
    region: str,
    page: Path,
    results: Path,
    load,
    render,
    what: str,
    results_flag: str = "--results",
) -> int:
    """The command line every table generator shares: print the region rendered from `load(results)`, or with
    `--write` put it into `page`. `what` names the table in the confirmation ("the speed table")."""
    ap = argparse.ArgumentParser(description=description)
    ap.add_argument("--write", action="store_true", help=f"replace the table in the page ({page.name})")
    ap.add_argument(results_flag, dest="results", metavar=results_flag.lstrip("-").upper(), type=Path, default=results)
    ap.add_argument("--page", type=Path, default=page)
    args = ap.parse_args(argv)
    table = render(load(args.results))
    if args.write:
        args.page.write_text(replace_region(args.page.read_text(), region, table))
        print(f"wrote {what} into {args.page}")
    else:
        print(table, end="")
    return 0
