"""Names and output paths are checked before anything is written, on every command.

Each test runs a command's real entry (its ``main``) with a name that would leave its folder
(``../../evil``, an absolute path where a name goes) or an output that cannot be right, and
checks the exit code, the one-line message naming the culprit, and that the whole of
``tmp_path`` is as the inputs left it: no file or folder appeared, none changed or went. The
traversals aim inside ``tmp_path`` (``--out tmp_path/a/b/...``) so that a write there is seen.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch
from factories import make_images, make_kitti, make_poses, make_store
from trainer_setup import tiny_config

from core.model import build_model
from ingest.mcap.writer import write_camera_log
from trainer import checkpoint as ckpt
from trainer.config import config_to_dict, load_config, save_config

TRAVERSAL = "../../evil"


def _tree(root: Path) -> dict[str, tuple[int, int] | None]:
    """Every path under ``root``: (size, mtime_ns) for a file, None for a folder."""
    out = {}
    for p in sorted(root.rglob("*")):
        st = p.lstat()
        out[p.relative_to(root).as_posix()] = None if p.is_dir() else (st.st_size, st.st_mtime_ns)
    return out


def _refused(capsys, rc: int, before: dict, root: Path, *named: str, code: int = 1) -> str:
    """The command exited ``code`` with one line on stderr naming each of ``named``, and
    ``root`` holds exactly what it held before."""
    err = capsys.readouterr().err.strip()
    assert rc == code, err
    after = _tree(root)
    assert after == before, (
        f"written: {sorted(set(after) - set(before))}, gone: {sorted(set(before) - set(after))}, "
        f"changed: {sorted(k for k in set(after) & set(before) if after[k] != before[k])}; {err}"
    )
    assert len(err.splitlines()) == 1 and "Traceback" not in err, err
    for name in named:
        assert name in err, err
    return err


def _absolute(tmp_path: Path) -> str:
    """An absolute path where a name is expected (inside tmp_path, so a write is seen)."""
    return str(tmp_path / "x")


def _names(tmp_path: Path) -> list[str]:
    return [TRAVERSAL, _absolute(tmp_path)]


def _log(path: Path, n: int = 4) -> Path:
    stamps = 1_700_000_000_000_000_000 + np.arange(n, dtype=np.int64) * 100_000_000
    write_camera_log(
        path, make_images(n, 32, 16), stamps, poses=make_poses(n), intrinsics=(20, 20, 16, 8),
        image_format="png",
    )  # fmt: skip
    return path


# ------------------------------------------------------------------------------------------
# ingest


@pytest.mark.parametrize("command", ["mcap", "rosbag"])
@pytest.mark.parametrize("which", [0, 1])
def test_ingest_recording_refuses_a_sequence_name_before_writing(tmp_path, capsys, command, which):
    """The reported case: the resume state .ingest/NAME.json was written (one folder above the
    store for ../../evil) before the name was refused."""
    from ingest.cli import main

    log = _log(tmp_path / "drive.mcap")
    name = _names(tmp_path)[which]
    before = _tree(tmp_path)
    out = tmp_path / "a" / "b" / "store"
    rc = main([command, str(log), "--out", str(out), "--sequence", name, "-q", "--workers", "1"])
    _refused(capsys, rc, before, tmp_path, f"sequence name {name!r}")


@pytest.mark.parametrize("which", [0, 1])
def test_ingest_kitti_refuses_a_sequence_name_before_writing(tmp_path, capsys, which):
    from ingest.cli import main

    src = make_kitti(tmp_path / "kitti", {"00": 3})
    name = _names(tmp_path)[which]
    before = _tree(tmp_path)
    out = tmp_path / "a" / "b" / "store"
    rc = main(["kitti", str(src), "--out", str(out), "--sequences", name, "-q", "--workers", "1"])
    _refused(capsys, rc, before, tmp_path, f"sequence name {name!r}")


def test_ingest_kitti_refuses_a_folder_the_store_cannot_name_before_writing(tmp_path, capsys):
    """A sequence folder whose name the store refuses: the store folder and the resume state
    were written first."""
    from ingest.cli import main

    src = make_kitti(tmp_path / "kitti", {"00": 3, "my seq": 3})
    before = _tree(tmp_path)
    out = tmp_path / "a" / "b" / "store"
    rc = main(["kitti", str(src), "--out", str(out), "-q", "--workers", "1"])
    _refused(capsys, rc, before, tmp_path, "'my seq'", "rename the folder")


@pytest.mark.parametrize("where", ["src", "inside", "file", "below-file"])
def test_ingest_out_that_cannot_be_right_is_refused(tmp_path, capsys, where):
    """--out the KITTI folder itself, inside it (a store in sequences/ is read as a sequence
    on the next run), an existing file (a log), or below a file: one line, nothing written."""
    from ingest.cli import main

    src = make_kitti(tmp_path / "kitti", {"00": 3})
    log = _log(tmp_path / "drive.mcap")
    out = {
        "src": src,
        "inside": src / "sequences" / "store",
        "file": log,
        "below-file": log / "store",
    }[where]
    before = _tree(tmp_path)
    if where in ("file", "below-file"):
        rc = main(["mcap", str(log), "--out", str(out), "-q", "--workers", "1"])
    else:
        rc = main(["kitti", str(src), "--out", str(out), "-q", "--workers", "1"])
    _refused(capsys, rc, before, tmp_path, f"--out {out}")


@pytest.mark.parametrize("where", ["name", "file"])
def test_ingest_synth_refuses_a_name_or_out_before_rendering(tmp_path, capsys, where):
    """A --follow file named ``...txt`` has the stem ``..``: OUT/sequences/.. is OUT itself."""
    from core.trajectory_io import write_kitti_poses
    from ingest.cli import main

    follow = tmp_path / ("...txt" if where == "name" else "00.txt")
    write_kitti_poses(follow, make_poses(4))
    (tmp_path / "taken").write_text("a file\n")
    out = tmp_path / "a" / "b" / "synth" if where == "name" else tmp_path / "taken"
    before = _tree(tmp_path)
    argv = ["synth", "--out", str(out), "--follow", str(follow), "--frames", "4", "--size",
            "32x16", "-q"]  # fmt: skip
    _refused(capsys, main(argv), before, tmp_path, "'..'" if where == "name" else f"--out {out}")


# ------------------------------------------------------------------------------------------
# python -m trainer.main


def _train_config(tmp_path: Path) -> tuple[Path, Path]:
    """A tiny store and a config TOML training on it (the run dir under a/b)."""
    store = make_store(tmp_path / "store", {"a": 8, "b": 8, "v": 6}, width=72, height=72)
    cfg = tiny_config(store, tmp_path / "a" / "b" / "run", "epochs=1")
    save_config(cfg, tmp_path / "run.toml")
    return store, tmp_path / "run.toml"


@pytest.mark.parametrize("which", [0, 1])
def test_trainer_refuses_a_sequence_name_before_writing(tmp_path, capsys, which):
    from trainer.main import main

    _, config = _train_config(tmp_path)
    name = _names(tmp_path)[which]
    before = _tree(tmp_path)
    rc = main(["--config", str(config), "--local", "-q", "--set",
               f"data.val_sequences={json.dumps([name])}"])  # fmt: skip
    _refused(capsys, rc, before, tmp_path, "data.val_sequences", repr(name))


@pytest.mark.parametrize("where", ["store", "inside-store", "file"])
def test_trainer_refuses_a_run_dir_that_cannot_be_right(tmp_path, capsys, where):
    """run_dir the store itself or inside it (checkpoints and config.toml among the shards),
    or an existing file (a FileExistsError traceback before)."""
    from trainer.main import main

    store, config = _train_config(tmp_path)
    (tmp_path / "taken").write_text("a file\n")
    run_dir = {"store": store, "inside-store": store / "run", "file": tmp_path / "taken"}[where]
    before = _tree(tmp_path)
    rc = main(["--config", str(config), "--local", "-q", "--run-dir", str(run_dir)])
    _refused(capsys, rc, before, tmp_path, f"run_dir {run_dir}")


# ------------------------------------------------------------------------------------------
# deploy


W, H = 80, 72  # the smallest sizes the encoder takes are 65 px


def _checkpoint(run_dir: Path, store: Path | str = "") -> Path:
    """A random-weight tiny model's checkpoint, as training writes it (no optimizer)."""
    cfg = load_config(
        None,
        ["model.width=0.0625", f"model.image_width={W}", f"model.image_height={H}",
         "model.dropout=0.0", "data.clip_length=3", f"data.store={json.dumps(str(store))}",
         'data.val_sequences=["a"]', 'data.train_sequences=["b"]'],
    )  # fmt: skip
    torch.manual_seed(0)
    model = build_model(cfg.model)
    state = {"model": model.state_dict(), "epoch": 3, "step": 30, "config": config_to_dict(cfg)}
    return Path(ckpt.save(run_dir / ckpt.dir_name(3), state))


def _kitti_sequence_at(folder: Path, n: int = 3) -> None:
    """A KITTI sequence folder at ``folder`` and its poses at ``folder``.txt: where a KITTI
    root's ``sequences/NAME`` and ``poses/NAME.txt`` lead for NAME ../../evil or an absolute
    path (the root two levels below)."""
    tmp = make_kitti(folder.parent / f"{folder.name}-src", {"s": n})
    shutil.move(tmp / "sequences" / "s", folder)
    shutil.move(tmp / "poses" / "s.txt", folder.with_name(folder.name + ".txt"))
    shutil.rmtree(tmp)


@pytest.mark.parametrize("which", [0, 1])
def test_deploy_infer_refuses_a_sequence_name_before_writing(tmp_path, capsys, which):
    """A KITTI root's --sequence ../../evil opened the folder two levels up, and its outputs
    went to OUT/../../evil.txt (an absolute name: to that path itself)."""
    from deploy.cli import main

    model = _checkpoint(tmp_path / "run")
    root = make_kitti(tmp_path / "kitti", {"00": 3})
    name = _names(tmp_path)[which]
    _kitti_sequence_at(tmp_path / "evil" if name == TRAVERSAL else Path(name))
    before = _tree(tmp_path)
    out = tmp_path / "a" / "b" / "vo"
    rc = main(["infer", str(model), str(root), "--sequence", name, "--out", str(out), "-q"])
    _refused(capsys, rc, before, tmp_path, f"sequence name {name!r}")


def test_deploy_infer_refuses_an_out_that_is_a_file(tmp_path, capsys):
    from deploy.cli import main

    model = _checkpoint(tmp_path / "run")
    root = make_kitti(tmp_path / "kitti", {"00": 3})
    (tmp_path / "taken").write_text("a file\n")
    before = _tree(tmp_path)
    out = tmp_path / "taken"
    rc = main(["infer", str(model), str(root / "sequences" / "00"), "--out", str(out), "-q"])
    _refused(capsys, rc, before, tmp_path, f"--out {out}")


@pytest.mark.parametrize("where", ["checkpoint", "run-dir", "inside", "file", "not-a-package"])
def test_deploy_export_refuses_an_out_it_cannot_replace(tmp_path, capsys, where):
    """--overwrite deletes --out before the package moves in: over the checkpoint itself, or
    the run folder holding it, the checkpoint was lost."""
    from deploy.cli import main

    model = _checkpoint(tmp_path / "run")
    (tmp_path / "taken").write_text("a file\n")
    (tmp_path / "notes").mkdir()
    (tmp_path / "notes" / "todo.txt").write_text("keep me\n")
    out = {
        "checkpoint": model,
        "run-dir": model.parent,
        "inside": model / "package",
        "file": tmp_path / "taken",
        "not-a-package": tmp_path / "notes",
    }[where]
    before = _tree(tmp_path)
    argv = ["export", str(model), "--format", "torchscript", "--out", str(out), "--overwrite"]
    _refused(capsys, main(argv), before, tmp_path, f"--out {out}")


# ------------------------------------------------------------------------------------------
# evaluate


def _run_with_store(tmp_path: Path) -> tuple[Path, Path]:
    store = make_store(tmp_path / "store", {"a": 5, "b": 5}, width=W, height=H)
    return _checkpoint(tmp_path / "run", store), store


@pytest.mark.parametrize("which", [0, 1])
def test_evaluate_checkpoint_refuses_a_sequence_name_before_writing(tmp_path, capsys, which):
    from deploy.evaluate.cli import main

    model, store = _run_with_store(tmp_path)
    name = _names(tmp_path)[which]
    before = _tree(tmp_path)
    out = tmp_path / "a" / "b" / "eval"
    rc = main(["checkpoint", str(model), "--store", str(store), "--sequences", name,
               "--out", str(out)])  # fmt: skip
    _refused(capsys, rc, before, tmp_path, f"sequence name {name!r}")


def test_evaluate_checkpoint_refuses_a_sequence_the_store_lacks_before_writing(tmp_path, capsys):
    from deploy.evaluate.cli import main

    model, store = _run_with_store(tmp_path)
    before = _tree(tmp_path)
    out = tmp_path / "a" / "b" / "eval"
    rc = main(["checkpoint", str(model), "--store", str(store), "--sequences", "zz",
               "--out", str(out)])  # fmt: skip
    _refused(capsys, rc, before, tmp_path, "zz")


@pytest.mark.parametrize("which", [0, 1])
def test_evaluate_serve_refuses_a_sequence_name_before_writing(tmp_path, capsys, which):
    """The eval database and RUN_DIR/eval/ were written before the name reached the store."""
    from deploy.evaluate.cli import main

    model, _ = _run_with_store(tmp_path)
    name = _names(tmp_path)[which]
    before = _tree(tmp_path)
    db = tmp_path / "a" / "b" / "eval.sqlite"
    rc = main(["serve", str(model.parent), "--db", str(db), "--sequences", name, "--once"])
    _refused(capsys, rc, before, tmp_path, f"sequence name {name!r}")


def test_evaluate_serve_refuses_a_db_that_is_a_folder(tmp_path, capsys):
    from deploy.evaluate.cli import main

    model, _ = _run_with_store(tmp_path)
    (tmp_path / "db").mkdir()
    before = _tree(tmp_path)
    rc = main(["serve", str(model.parent), "--db", str(tmp_path / "db"), "--once"])
    _refused(capsys, rc, before, tmp_path, f"--db {tmp_path / 'db'}")


@pytest.mark.parametrize("which", [0, 1])
def test_evaluate_report_refuses_a_sequence_name_before_writing(tmp_path, capsys, which):
    from deploy.evaluate.cli import main

    model, _ = _run_with_store(tmp_path)
    name = _names(tmp_path)[which]
    before = _tree(tmp_path)
    out = tmp_path / "a" / "b" / "report"
    rc = main(["report", str(model.parent), "--db", str(tmp_path / "a" / "eval.sqlite"),
               "--sequences", name, "--out", str(out)])  # fmt: skip
    _refused(capsys, rc, before, tmp_path, f"sequence name {name!r}")


@pytest.mark.parametrize("key", ["runs", "stores"])
@pytest.mark.parametrize("which", [0, 1])
def test_evaluate_nightly_refuses_a_run_or_store_name_before_writing(tmp_path, capsys, key, which):
    """A run's and a store's name are folders of the night (OUT/NIGHT/RUN/STORE/)."""
    import tomli_w

    from deploy.evaluate.cli import main

    model, store = _run_with_store(tmp_path)
    name = _names(tmp_path)[which]
    cfg = {
        "db": str(tmp_path / "a" / "eval.sqlite"),
        "out": str(tmp_path / "a" / "b" / "nightly"),
        "runs": [{"name": "tiny", "run_dir": str(model.parent)}],
        "stores": [{"name": "toy", "store": str(store), "sequences": ["a"]}],
    }
    cfg[key][0]["name"] = name
    (tmp_path / "nightly.toml").write_text(tomli_w.dumps(cfg))
    before = _tree(tmp_path)
    rc = main(["nightly", "--config", str(tmp_path / "nightly.toml")])
    _refused(capsys, rc, before, tmp_path, f"{key}[0].name", repr(name))
