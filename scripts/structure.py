#!/usr/bin/env python3
"""The house rules, measured: files over 450 lines, functions over 80, and import cycles between
the crate's modules (by `crate::` / `super::` paths outside comments and test modules).

    python3 scripts/structure.py [SRC_DIR]      # default: src

Written by hand because the tools that draw Rust module graphs (cargo-modules and the like) need
a build and an install that CI does not have; this reads the sources as text, which is enough to
check the rules (a function's length is counted from its `fn` line to its closing brace).
"""
import re
import sys
from pathlib import Path

FILE_LIMIT, FN_LIMIT = 450, 80


def module_of(root: Path, path: Path) -> str | None:
    parts = list(path.relative_to(root).with_suffix("").parts)
    if parts[-1] == "mod":
        parts = parts[:-1]
    return None if parts in (["lib"], ["main"]) else "::".join(parts)


def code_of(text: str) -> str:
    cut = text.find("#[cfg(test)]\nmod tests")
    text = text[:cut] if cut >= 0 else text
    return "\n".join(line for line in text.split("\n") if not line.lstrip().startswith("//"))


def long_functions(path: Path) -> list[tuple[int, str]]:
    lines, out, i = path.read_text().split("\n"), [], 0
    while i < len(lines):
        m = re.match(r"^(\s*)(pub(\([a-z]+\))? )?(async )?(unsafe )?(const )?fn (\w+)", lines[i])
        if not m:
            i += 1
            continue
        indent, name, j = len(m.group(1)), m.group(7), i
        while j < len(lines) and not lines[j].rstrip().endswith(("{", ";")):
            j += 1
        if j < len(lines) and lines[j].rstrip().endswith("{"):
            k = j + 1
            while k < len(lines) and not (lines[k].startswith(" " * indent + "}") and lines[k][indent + 1:indent + 2] in ("", " ", ",", ")")):
                k += 1
            if k - i + 1 > FN_LIMIT:
                out.append((k - i + 1, name))
        i = j + 1
    return out


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components of more than one module (Tarjan)."""
    index, low, stack, on, found, counter = {}, {}, [], set(), [], [0]

    def visit(v):
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on.add(v)
        for w in graph.get(v, ()):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = []
            while True:
                w = stack.pop()
                on.discard(w)
                component.append(w)
                if w == v:
                    break
            if len(component) > 1:
                found.append(sorted(component))

    for v in list(graph):
        if v not in index:
            visit(v)
    return found


def main() -> None:
    sys.setrecursionlimit(10_000)
    root = Path(sys.argv[1] if len(sys.argv) > 1 else "src")
    files = sorted(root.rglob("*.rs"))
    modules = {m: p for p in files if (m := module_of(root, p))}
    refs: dict[str, set[str]] = {}
    for m, p in modules.items():
        code = code_of(p.read_text())
        base = m.split("::")[:-1]
        found = set(re.findall(r"crate::((?:\w+::)*\w+)", code))
        found |= {"::".join(base + [r]) for r in re.findall(r"\bsuper::((?:\w+::)*\w+)", code)}
        refs[m] = found

    def resolve(ref: str) -> str | None:
        parts = ref.split("::")
        return next(("::".join(parts[:k]) for k in range(len(parts), 0, -1) if "::".join(parts[:k]) in modules), None)

    graph = {m: {t for r in rs if (t := resolve(r)) and t != m and not m.startswith(t + "::")} for m, rs in refs.items()}
    top: dict[str, set[str]] = {}
    for m, targets in graph.items():
        for t in targets:
            if m.split("::")[0] != t.split("::")[0]:
                top.setdefault(m.split("::")[0], set()).add(t.split("::")[0])
    long_files = [(n, p) for p in files if (n := len(p.read_text().split("\n")) - 1) > FILE_LIMIT]
    long_fns = [(n, f"{p.relative_to(root)}::{name}") for p in files for n, name in long_functions(p)]
    print(f"files over {FILE_LIMIT} lines: {len(long_files)}")
    for n, p in sorted(long_files, reverse=True):
        print(f"  {n:5} {p.relative_to(root)}")
    print(f"functions over {FN_LIMIT} lines: {len(long_fns)}")
    for n, name in sorted(long_fns, reverse=True):
        print(f"  {n:5} {name}")
    print(f"import cycles between files: {cycles(graph) or 'none'}")
    print(f"import cycles between top-level modules: {cycles(top) or 'none'}")


if __name__ == "__main__":
    main()
