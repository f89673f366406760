"""Report the import cycles among the project's modules (exit code 1 if there is one).

Every ``import`` and ``from ... import`` counts, at module level or inside a function: an
import inside a function that closes a cycle still ties the two modules together.  Importing
``a.b.c`` also runs the packages ``a.b`` and ``a`` (their ``__init__``), so those count too,
except the importer's own parent packages.

    python scripts/import_cycles.py [PACKAGE_DIR ...]      # default: jaxpen calibrate
"""

import ast
import os
import sys

ROOT = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..")


def modules(packages):
    """``{module name: (path, is a package)}`` of the ``.py`` files below the packages."""
    found = {}
    for package in packages:
        for folder, _, files in os.walk(os.path.join(ROOT, package)):
            parts = os.path.relpath(folder, ROOT).split(os.sep)
            for name in files:
                if name.endswith(".py"):
                    init = name == "__init__.py"
                    dotted = ".".join(parts if init else parts + [name[:-3]])
                    found[dotted] = (os.path.join(folder, name), init)
    return found


def imports(name, path, is_package, known):
    """The known modules that module ``name`` imports, with the packages that run first."""
    base = name.split(".") if is_package else name.split(".")[:-1]
    targets = set()
    for node in ast.walk(ast.parse(open(path, encoding="utf-8").read(), path)):
        if isinstance(node, ast.Import):
            targets.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            head = base[:len(base) - node.level + 1] if node.level else []
            module = ".".join(head + ([node.module] if node.module else []))
            targets.add(module)
            targets.update(f"{module}.{alias.name}" for alias in node.names)
    own = {".".join(base[:k]) for k in range(1, len(base) + 1)}
    edges = set()
    for target in targets:
        parts = target.split(".")
        for k in range(1, len(parts) + 1):
            prefix = ".".join(parts[:k])
            if prefix in known and prefix not in own and prefix != name:
                edges.add(prefix)
    return edges


def cycles(graph):
    """The strongly connected components of more than one module (Tarjan)."""
    index, low, stack, on, out = {}, {}, [], set(), []

    def visit(v):
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in sorted(graph[v]):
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
                out.append(sorted(component))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return out


def main(packages):
    known = modules(packages)
    graph = {name: imports(name, path, init, known) for name, (path, init) in known.items()}
    found = cycles(graph)
    edges = sum(len(e) for e in graph.values())
    print(f"{len(graph)} modules, {edges} imports among them (packages: {', '.join(packages)})")
    for component in found:
        print("cycle: " + ", ".join(component))
        for v in component:
            print(f"  {v} -> {', '.join(sorted(graph[v] & set(component)))}")
    print(f"{len(found)} import cycle(s)")
    return 1 if found else 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:] or ["jaxpen", "calibrate"]))
