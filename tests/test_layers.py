"""The architecture stays visible: data flow one way through the modules (CONVENTIONS).

demo -> dmp -> adaptation -> sim -> metrics -> sweep / bench -> io / plots / cli. Every import
statement of the package, also those inside functions, is read with `ast`.
"""

import ast
import os

import pytest

ROOT = os.path.join(
    os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "bioimp"
)


def _modules():
    for folder, _, files in os.walk(ROOT):
        for name in files:
            if name.endswith(".py"):
                path = os.path.join(folder, name)
                rel = os.path.relpath(path, os.path.dirname(ROOT))[:-3]
                yield rel.replace(os.sep, ".").removesuffix(".__init__"), path


def _imports(path):
    """Every bioimp module an import statement names (``from a.b import c`` gives a.b and a.b.c)."""
    out = set()
    for node in ast.walk(ast.parse(open(path).read())):
        if isinstance(node, ast.ImportFrom) and (node.module or "").startswith(
            "bioimp"
        ):
            out.add(node.module)
            out.update(f"{node.module}.{a.name}" for a in node.names)
        elif isinstance(node, ast.Import):
            out.update(a.name for a in node.names if a.name.startswith("bioimp"))
    return out


IMPORTS = {mod: _imports(path) for mod, path in _modules()}


def _reaches(mod, prefixes):
    return sorted(
        t
        for t in IMPORTS[mod]
        if any(t == p or t.startswith(p + ".") for p in prefixes)
    )


@pytest.mark.parametrize("mod", ["bioimp.dmp", "bioimp.adaptation", "bioimp.metrics"])
def test_the_numerical_core_imports_no_physics_and_no_tooling(mod):
    assert not _reaches(
        mod,
        [
            "bioimp.sim",
            "bioimp.robots",
            "bioimp.tasks",
            "bioimp.sweep",
            "bioimp.bench",
            "bioimp.cli",
            "bioimp.params",
            "bioimp.video",
        ],
    )
    source = open(os.path.join(ROOT, mod.split(".")[1] + ".py")).read()
    assert "import mujoco" not in source and "from mujoco" not in source


def test_sim_imports_no_layer_above_it():
    for mod in (m for m in IMPORTS if m.startswith("bioimp.sim")):
        assert not _reaches(
            mod,
            [
                "bioimp.sweep",
                "bioimp.fit",
                "bioimp.cli",
                "bioimp.bench",
                "bioimp.figures",
                "bioimp.params",
                "bioimp.tasks",
                "bioimp.video",
            ],
        ), mod


def test_nothing_imports_the_cli_and_no_backend_imports_the_other():
    assert [
        m for m in IMPORTS if m != "bioimp.cli" and _reaches(m, ["bioimp.cli"])
    ] == []
    assert not _reaches("bioimp.sim.mjx_backend", ["bioimp.sim.mujoco_backend"])
    assert not _reaches("bioimp.sim.mujoco_backend", ["bioimp.sim.mjx_backend"])


def test_videos_sit_at_the_top_beside_the_cli():
    """`bioimp.video` reads runs of every layer (reproduce, sweep, fit); only the CLI uses it."""
    assert [m for m in IMPORTS if _reaches(m, ["bioimp.video"])] == ["bioimp.cli"]


def _graph(paths):
    """Module -> the bioimp modules its import statements run, packages included: ``from a
    import b`` reaches the module a.b where there is one (the package a's __init__ runs first,
    but a module of a package importing its sibling is no circle of the design), else a; a
    name below a module (``from a.b import c``) reaches a.b."""

    def resolve(name):
        while name and name not in paths:
            name = name.rpartition(".")[0]
        return name

    graph = {}
    for mod, path in paths.items():
        out = set()
        for node in ast.walk(ast.parse(open(path).read())):
            if isinstance(node, ast.ImportFrom) and (node.module or "").startswith(
                "bioimp"
            ):
                for a in node.names:
                    sub = f"{node.module}.{a.name}"
                    out.add(sub if sub in paths else resolve(node.module))
            elif isinstance(node, ast.Import):
                out.update(
                    resolve(a.name) for a in node.names if a.name.startswith("bioimp")
                )
        graph[mod] = out - {mod, ""}
    return graph


def _circle(graph):
    """One import circle of ``graph`` as a list of modules (first = last), or None."""
    state = {}

    def visit(m, path):
        if state.get(m) == "open":
            return path[path.index(m) :] + [m]
        if state.get(m) == "done":
            return None
        state[m] = "open"
        for t in sorted(graph.get(m, ())):
            found = visit(t, path + [m])
            if found:
                return found
        state[m] = "done"
        return None

    for m in sorted(graph):
        found = visit(m, [])
        if found:
            return found
    return None


GRAPH = _graph(dict(_modules()))


def test_no_import_circles_between_modules():
    """Transitively, every import statement (also those inside functions) and the packages'
    __init__ files included: no module's imports lead back to it."""
    circle = _circle(GRAPH)
    assert circle is None, " -> ".join(circle)


def test_an_injected_circle_is_found():
    """The walk finds a circle that runs through a package and a function-level import: the
    tasks package reading a spec field, as the DMP's integer check once led back to it."""
    injected = {m: set(ts) for m, ts in GRAPH.items()}
    injected["bioimp.dmp"].add("bioimp._fields")
    assert "bioimp.tasks" in _circle(injected)  # _fields -> tasks -> _task -> dmp
    assert _circle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]
    assert _circle({"a": {"b"}, "b": set()}) is None
