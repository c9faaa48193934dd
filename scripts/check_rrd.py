"""Reads an `npf view` recording back with the Rerun SDK (`pip install rerun-sdk==0.35.0`) and
checks that it holds every entity `npf view --list` says it wrote, with its archetype, and the
arm's timelines.

    python3 scripts/check_rrd.py demo.rrd listing.tsv

`listing.tsv` is the output of `npf view TARGET --list`: one `/path<TAB>Kind<TAB>count[ @step N]`
line per logged entity."""

import re
import sys

import rerun as rr


def unescape(path: str) -> str:
    """Rerun prints entity paths with `[`, `=`, `,` and the like escaped by a backslash."""
    return re.sub(r"\\(.)", r"\1", path)


def main(rrd: str, listing: str) -> int:
    want = {}
    timed = set()
    for line in open(listing, encoding="utf-8"):
        path, kind, rest = line.rstrip("\n").split("\t")
        want.setdefault(path, set()).add(kind)
        if "@step" in rest:
            timed.add(path)
    if not want:
        print(f"{listing}: lists no entities", file=sys.stderr)
        return 1
    store = rr.experimental.RrdReader(rrd).stream().collect()
    schema = store.schema()
    have = {}
    for c in schema.component_columns():
        have.setdefault(unescape(c.entity_path), set()).add((c.archetype or "").rsplit(".", 1)[-1])
    problems = []
    for path, kinds in sorted(want.items()):
        missing = kinds - have.get(path, set())
        if missing:
            problems.append(f"{path}: no {', '.join(sorted(missing))} (has {sorted(have.get(path, set()))})")
    index = {c.name for c in schema.index_columns()}
    if timed and not {"step", "time"} <= index:
        problems.append(f"timelines: want step and time, the recording has {sorted(index)}")
    summary = [unescape(s) for s in store.summary().splitlines()]
    for path in sorted(timed):
        rows = [s for s in summary if s.startswith(path + " ") and "static=False" in s]
        if not rows:
            problems.append(f"{path}: no temporal chunk")
    for p in problems:
        print(f"{rrd}: {p}", file=sys.stderr)
    print(
        f"{rrd}: {len(want)} entities ({len(timed)} on the timelines) read back"
        + ("" if not problems else f"; {len(problems)} problem(s)")
    )
    return 1 if problems else 0


if __name__ == "__main__":
    if len(sys.argv) != 3:
        print(__doc__, file=sys.stderr)
        sys.exit(2)
    sys.exit(main(sys.argv[1], sys.argv[2]))
