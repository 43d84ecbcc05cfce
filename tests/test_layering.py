"""The layering: `core` imports nothing of the project's other packages, `ingest` nothing of
`trainer` or `deploy`, `trainer` nothing of `deploy` (the data flows one way)."""

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _imports(path: Path) -> set[str]:
    names = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            names |= {a.name.split(".")[0] for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names.add(node.module.split(".")[0])
    return names


def test_core_imports_no_other_project_package():
    import sys

    # What core/__init__.py says core may import, besides the standard library and itself.
    allowed = {"numpy", "scipy", "pyarrow", "torch", "cv2", "core", "__future__"}
    for path in (ROOT / "core").rglob("*.py"):
        bad = _imports(path) - allowed - set(sys.stdlib_module_names)
        assert not bad, f"{path.relative_to(ROOT)} imports {sorted(bad)}"


def test_ingest_does_not_import_trainer_or_deploy():
    for path in (ROOT / "ingest").rglob("*.py"):
        bad = _imports(path) & {"trainer", "deploy"}
        assert not bad, f"{path.relative_to(ROOT)} imports {sorted(bad)}"


def test_trainer_does_not_import_deploy():
    for path in (ROOT / "trainer").rglob("*.py"):
        bad = _imports(path) & {"deploy"}
        assert not bad, f"{path.relative_to(ROOT)} imports {sorted(bad)}"


def test_the_trainer_finds_the_eval_service_by_entry_point():
    from deploy.evaluate.service import validate_checkpoint
    from trainer.launch import validator

    assert validator("kitti") is validate_checkpoint


def test_every_third_party_import_is_a_declared_dependency():
    """What the code and the tests import is in pyproject.toml (tests: in the dev extra too),
    so a fresh `pip install -e .[dev]` runs them; pyyaml and pillow were missing once."""
    import re
    import sys
    import tomllib
    from importlib.metadata import packages_distributions

    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]

    def names(reqs):
        return {re.split(r"[<>=!~\[ ;]", r, maxsplit=1)[0].lower().replace("_", "-") for r in reqs}

    runtime = names(project["dependencies"])
    dev = runtime | names(project["optional-dependencies"]["dev"])
    dists = packages_distributions()
    ours = {"core", "ingest", "trainer", "deploy"} | {  # and the helpers tests import by path
        p.stem for folder in ("tests", "bench") for p in (ROOT / folder).glob("*.py")
    }
    for folder, declared in (("core", runtime), ("ingest", runtime), ("trainer", runtime),
                             ("deploy", runtime), ("tests", dev)):  # fmt: skip
        for path in (ROOT / folder).rglob("*.py"):
            for mod in _imports(path) - ours - set(sys.stdlib_module_names) - {"__future__"}:
                found = {d.lower().replace("_", "-") for d in dists.get(mod, [])}
                assert found & declared, (
                    f"{path.relative_to(ROOT)} imports {mod} ({found or 'not installed'}), not declared"
                )


# ------------------------------------------------------------------------------------------
# The house: no import circles, no function a newcomer cannot read in one screenful or two

PARTS = ("core", "ingest", "trainer", "deploy")


def _modules() -> dict[str, Path]:
    """Dotted module name -> file, for the four parts and bench/ (its scripts import each other
    as top-level modules, ``import common``: named ``bench.common`` here)."""
    mods = {}
    for part in (*PARTS, "bench"):
        for path in (ROOT / part).rglob("*.py"):
            parts = list(path.relative_to(ROOT).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts.pop()
            mods[".".join(parts)] = path
    return mods


def import_graph() -> dict[str, set[str]]:
    """Module -> the project modules it imports (at the top or inside a function: a circle
    through a function-level import is still a circle). ``from pkg import sub`` where ``sub``
    is a module is an edge to ``pkg.sub`` only; a module's implicit import of its own parent
    packages is not counted (Python runs them first either way)."""
    mods = _modules()

    def resolve(name: str) -> str | None:
        while name and name not in mods:
            name = name.rpartition(".")[0]
        return name or None

    graph = {m: set() for m in mods}
    for mod, path in mods.items():
        package = mod if path.name == "__init__.py" else mod.rpartition(".")[0]
        bench = mod.split(".")[0] == "bench"
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Import):
                targets = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                base = node.module or ""
                if node.level:
                    up = package.split(".")[: len(package.split(".")) - node.level + 1]
                    base = ".".join(up + ([base] if base else []))
                subs = [f"{base}.{a.name}" for a in node.names]
                targets = [t for t in subs if t in mods or f"bench.{t}" in mods and bench]
                if len(targets) < len(subs):
                    targets.append(base)
            else:
                continue
            for target in targets:
                if bench and f"bench.{target}" in mods:
                    target = f"bench.{target}"
                found = resolve(target)
                if found and found != mod and not mod.startswith(found + "."):
                    graph[mod].add(found)
    return graph


def _circles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components of more than one module (Tarjan, iterative)."""
    index, low, stack, on, out, counter = {}, {}, [], set(), [], [0]

    def visit(root):
        work = [(root, iter(sorted(graph[root])))]
        index[root] = low[root] = counter[0]
        counter[0] += 1
        stack.append(root)
        on.add(root)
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
                    comp = []
                    while True:
                        w = stack.pop()
                        on.discard(w)
                        comp.append(w)
                        if w == v:
                            break
                    if len(comp) > 1:
                        out.append(sorted(comp))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return out


def test_no_import_circles():
    circles = _circles(import_graph())
    assert not circles, f"modules that import each other in a loop: {circles}"


def test_the_circle_finder_finds_a_circle():
    """The check above can fail: a loop of three and a pair are found, a chain is not."""
    graph = {"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"e"}, "e": {"d"}, "f": {"a"}, "g": set()}
    assert sorted(_circles(graph)) == [["a", "b", "c"], ["d", "e"]]
    assert _circles({"a": {"b"}, "b": {"c"}, "c": set()}) == []


def _functions(part: str):
    for path in sorted((ROOT / part).rglob("*.py")):
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                yield path.relative_to(ROOT), node


MAX_FUNCTION_LINES = 100


def test_no_function_over_100_lines():
    long = [
        f"{path}:{node.lineno} {node.name} ({node.end_lineno - node.lineno + 1} lines)"
        for part in PARTS
        for path, node in _functions(part)
        if node.end_lineno - node.lineno + 1 > MAX_FUNCTION_LINES
    ]
    assert not long, "functions over 100 lines (split them into named steps): " + "; ".join(long)


def test_the_training_loop_reads_as_the_recipe():
    """trainer/loop.py: run is the recipe (at most 60 lines), each step a named function."""
    (node,) = [
        n for p, n in _functions("trainer") if str(p) == "trainer/loop.py" and n.name == "run"
    ]
    assert node.end_lineno - node.lineno + 1 <= 60


def test_no_fault_injection_in_production_code():
    """The recovery tests kill a rank through a step hook they install (``run(on_step=...)``,
    tests/test_trainer_ray.py: KillAt); no production step reads an environment switch."""
    for part in PARTS:
        for path in (ROOT / part).rglob("*.py"):
            text = path.read_text()
            assert "POSECONVGRU_FAULT" not in text and "_maybe_fault" not in text, path
