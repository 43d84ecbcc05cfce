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
    for path in (ROOT / "core").rglob("*.py"):
        bad = _imports(path) & {"ingest", "trainer", "deploy", "ray", "mcap"}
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
