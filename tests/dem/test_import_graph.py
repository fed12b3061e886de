"""No import cycle through the DEM: the graph of granular_jax's imports (module level and inside
functions, read from the source with ``ast``) has no strongly connected component that holds
a module of granular_jax.dem or of the DEM's command line (granular_jax.cli.dem*, cli.lammps)."""

import ast
import pathlib

ROOT = pathlib.Path(__file__).resolve().parents[2] / "granular_jax"


def _graph():
    mods = {}
    for p in ROOT.rglob("*.py"):
        parts = list(p.relative_to(ROOT.parent).with_suffix("").parts)
        mods[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = p
    graph = {}
    for m, p in mods.items():
        pkg = m if p.name == "__init__.py" else m.rsplit(".", 1)[0]
        edges = set()
        for node in ast.walk(ast.parse(p.read_text())):
            if isinstance(node, ast.Import):
                targets = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                base = pkg.split(".")[: len(pkg.split(".")) - node.level + 1] if node.level else []
                src = ".".join(base + ([node.module] if node.module else []))
                subs = [f"{src}.{a.name}" for a in node.names if f"{src}.{a.name}" in mods]
                targets = subs + ([src] if len(subs) < len(node.names) else [])
            else:
                continue
            edges |= {t for t in targets if t in mods and t != m}
        graph[m] = edges
    return graph


def _cycles(graph):
    """Strongly connected components with more than one module (Tarjan)."""
    index, low, stack, on, out = {}, {}, [], set(), []

    def visit(v):
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in graph[v]:
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    for v in graph:
        if v not in index:
            visit(v)
    return out


def test_no_import_cycle_through_the_dem():
    graph = _graph()
    assert "granular_jax.dem.sim" in graph and graph["granular_jax.cli.dem"]
    ours = ("granular_jax.dem", "granular_jax.cli.dem", "granular_jax.cli.lammps")
    bad = [c for c in _cycles(graph) if any(m == o or m.startswith(o) for m in c for o in ours)]
    assert not bad, bad
