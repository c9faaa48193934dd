#!/usr/bin/env python3
"""Extracts the paper's reported numbers (its LaTeX macros) into reports/paper_numbers.csv.

LaTeX semantics: \\newcommand and \\renewcommand set a macro, \\providecommand sets it only when
it is not set yet; the last setting wins. Only the macros the report's tables use are kept
(Pose*, Abl*, Seg*). Usage: scripts/paper_numbers.py PAPER.tex > reports/paper_numbers.csv
"""
import re
import sys

text = open(sys.argv[1], encoding="utf-8").read()
defs = {}
for kind, name, value in re.findall(
    r"\\(newcommand|renewcommand|providecommand)\{\\([A-Za-z]+)\}\{([^{}]*)\}", text
):
    if kind == "providecommand" and name in defs:
        continue
    defs[name] = value.replace("$\\pm$", "±").strip()
print("macro,value")
for name in sorted(defs):
    if name.startswith(("Pose", "Abl", "Seg")):
        v = defs[name]
        print(f"{name},\"{v}\"" if "," in v else f"{name},{v}")
