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
