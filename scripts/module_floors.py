#!/usr/bin/env python3
"""The library's top-level module graph: which module uses which (`crate::m`, `use crate::{m, ..}`),
the cycles, and the floors (longest dependency chain, counting the root re-exports of lib.rs as
the module that defines them). Usage: scripts/module_floors.py [src]"""
import re, sys, pathlib, functools

src = pathlib.Path(sys.argv[1] if len(sys.argv) > 1 else "src")
mods = {}
for p in sorted(src.rglob("*.rs")):
    rel = p.relative_to(src)
    if rel.parts[0] == "bin":
        continue
    m = rel.parts[0].removesuffix(".rs") if len(rel.parts) > 1 else rel.stem
    mods.setdefault(m, []).append(p)
mods["lib"] = [src / "lib.rs"]
# Root names re-exported or defined in lib.rs, mapped to their home module.
lib = (src / "lib.rs").read_text()
root = {}
for m, name in re.findall(r"pub use (\w+)::\{?([\w, ]+)\}?;", lib):
    for n in name.split(","):
        root[n.strip()] = m
for n in re.findall(r"pub (?:struct|enum|const|fn|static|trait) (\w+)", lib):
    root[n] = "lib"
edges = {m: set() for m in mods}
for m, files in mods.items():
    for p in files:
        t = re.sub(r"//.*", "", p.read_text())
        for a in re.findall(r"crate::(\w+)", t):
            d = a if a in mods else root.get(a)
            if d and d != m:
                edges[m].add(d)
        if m == "lib":
            for a in re.findall(r"^use (\w+)::", t, re.M):
                if a in mods:
                    edges[m].add(a)
        for group in re.findall(r"crate::\{([^}]*)\}", t, re.S):
            for a in re.findall(r"(?<![:\w])(\w+)", group):
                d = a if a in mods else root.get(a)
                if d and d != m:
                    edges[m].add(d)
edges.setdefault("lib", set())

def cycles():
    out = []
    for a in edges:
        for b in edges[a]:
            if a in edges.get(b, ()):
                if a < b:
                    out.append((a, b))
    return out

@functools.lru_cache(None)
def floor(m, stack=()):
    if m in stack:
        return 0
    return 1 + max((floor(d, stack + (m,)) for d in edges.get(m, ())), default=0)

for m in sorted(edges, key=lambda m: (floor(m), m)):
    print(f"{floor(m):2d}  {m:12s} -> {', '.join(sorted(edges[m]))}")
print("floors:", max(floor(m) for m in edges))
print("two-way pairs:", cycles() or "none")
