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


def test_no_import_circles_between_modules():
    """Package __init__ files re-export their modules and are left out of the walk."""
    packages = {m for m, p in _modules() if p.endswith("__init__.py")}
    graph = {
        m: {t for t in ts if t in IMPORTS and t not in packages}
        for m, ts in IMPORTS.items()
        if m not in packages
    }
    state = {}

    def visit(m, path):
        if state.get(m) == "open":
            raise AssertionError(" -> ".join(path[path.index(m) :] + [m]))
        if state.get(m) == "done":
            return
        state[m] = "open"
        for t in graph.get(m, ()):
            visit(t, path + [m])
        state[m] = "done"

    for m in graph:
        visit(m, [])
