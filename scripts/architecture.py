"""The package's rooms and the imports between them, read from the source with `ast`.

    python scripts/architecture.py [PACKAGE_DIR]

A room is a top-level part of the package (a subpackage or a module). Printed: each room's
modules and lines; the arrows between rooms (pairs and import statements, function-level
imports included); circles of modules (strongly connected sets in the import graph, where
``from bioimp.sim import _chain`` counts as importing ``bioimp.sim._chain`` alone); pairs of
rooms importing each other. `tests/test_layers.py` holds the layering rules themselves.
"""

import ast
import collections
import os
import sys


def modules(root: str) -> dict:
    out = {}
    for folder, _, files in os.walk(root):
        for name in files:
            if name.endswith(".py"):
                path = os.path.join(folder, name)
                rel = os.path.relpath(path, os.path.dirname(root))[:-3]
                out[rel.replace(os.sep, ".").removesuffix(".__init__")] = path
    return out


def imports(path: str, known) -> set:
    out = set()
    for node in ast.walk(ast.parse(open(path).read())):
        if isinstance(node, ast.ImportFrom) and (node.module or "").startswith(
            "bioimp"
        ):
            subs = [f"{node.module}.{a.name}" for a in node.names]
            subs = [s for s in subs if s in known]
            out.update(subs)
            if len(subs) < len(node.names):  # a name the module (or package) defines
                out.add(node.module)
        elif isinstance(node, ast.Import):
            out.update(a.name for a in node.names if a.name.startswith("bioimp"))
    return {t for t in out if t in known}


def circles(graph: dict) -> list:
    """Strongly connected sets of more than one module (Tarjan, iterative)."""
    index, low, stack, on, found, counter = {}, {}, [], set(), [], [0]
    for start in graph:
        if start in index:
            continue
        work = [(start, iter(sorted(graph[start])))]
        index[start] = low[start] = counter[0]
        counter[0] += 1
        stack.append(start)
        on.add(start)
        while work:
            v, children = work[-1]
            for w in children:
                if w not in index:
                    index[w] = low[w] = counter[0]
                    counter[0] += 1
                    stack.append(w)
                    on.add(w)
                    work.append((w, iter(sorted(graph[w]))))
                    break
                if w in on:
                    low[v] = min(low[v], index[w])
            else:
                work.pop()
                if work:
                    low[work[-1][0]] = min(low[work[-1][0]], low[v])
                if low[v] == index[v]:
                    group = []
                    while True:
                        w = stack.pop()
                        on.discard(w)
                        group.append(w)
                        if w == v:
                            break
                    if len(group) > 1:
                        found.append(sorted(group))
    return found


def main() -> None:
    root = sys.argv[1] if len(sys.argv) > 1 else "bioimp"
    mods = modules(root)
    graph = {m: imports(p, mods) - {m} for m, p in mods.items()}
    room = lambda m: m.split(".")[1] if "." in m else m
    sizes = collections.defaultdict(lambda: [0, 0])
    for m, p in mods.items():
        sizes[room(m)][0] += 1
        sizes[room(m)][1] += sum(1 for _ in open(p))
    print(f"{len(sizes)} rooms")
    for name, (n, lines) in sorted(sizes.items(), key=lambda x: -x[1][1]):
        print(f"  {name:14s} {n:3d} modules {lines:6d} lines")
    arrows = collections.Counter(
        (room(m), room(t))
        for m, targets in graph.items()
        for t in targets
        if room(m) != room(t) and "." in t
    )
    print(f"arrows between rooms: {len(arrows)} pairs, {sum(arrows.values())} imports")
    print(f"circles of modules: {circles(graph) or 'none'}")
    mutual = sorted({tuple(sorted(p)) for p in arrows if p[::-1] in arrows})
    print(f"rooms importing each other: {mutual or 'none'}")


if __name__ == "__main__":
    main()
