"""bench/train.py --gpu (bench/train_gpu.py) and bench/gpu.sh, on the code paths a CPU runs: the
modes, the summary lines, the JSON, a failing mode, a SIGTERM, DDP over gloo. The CUDA paths
(synchronize, peak memory, NCCL) run only on a GPU machine (bash bench/gpu.sh)."""

from __future__ import annotations

import json
import math
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

ROOT = Path(__file__).resolve().parents[1]
SUMMARY = re.compile(r"^bench: (\w+) ratio=(\d+\.\d+) target=(\d+\.\d+) (pass|FAIL)$")
TINY = ["--device", "cpu", "--size", "128x72", "--width", "0.125", "--batch", "2",
        "--clip-length", "3", "--steps", "2", "--warmup", "1"]  # fmt: skip


def _bench(tmp_path: Path, *args: str) -> tuple[subprocess.CompletedProcess, dict]:
    out = tmp_path / "gpu.json"
    cmd = [sys.executable, "bench/train.py", "--gpu", *TINY, "--json", str(out), *args]
    p = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=120)
    return p, json.loads(out.read_text()) if out.exists() else {}


def _summary(stdout: str) -> dict[str, tuple[float, float, str]]:
    """The trailing ``bench:`` lines (they must be the last lines), by name."""
    lines = stdout.rstrip("\n").splitlines()
    tail = []
    while lines and lines[-1].startswith("bench: "):
        tail.insert(0, lines.pop())
    assert tail, stdout
    found = {}
    for line in tail:
        m = SUMMARY.match(line)
        assert m, line
        found[m[1]] = (float(m[2]), float(m[3]), m[4])
    return found


def _cpu_bf16() -> bool:
    try:
        with torch.autocast("cpu", dtype=torch.bfloat16):
            torch.nn.Conv2d(6, 4, 3)(torch.rand(1, 6, 8, 8)).sum()
        return True
    except Exception:
        return False


def test_modes_summary_json_and_a_failing_mode(tmp_path):
    # The default modes in their order; torch.compile takes ~1 min on this CPU, so an injected
    # failure stands in for it: reported as FAIL with its reason, the other modes still run.
    bf16 = _cpu_bf16()
    modes = ["fp32", *(["bf16-cl"] if bf16 else []), "bf16-cl-compile"]
    p, res = _bench(tmp_path, "--modes", ",".join(modes), "--fail-mode", "bf16-cl-compile")
    assert p.returncode == 1, p.stdout + p.stderr  # a mode failed
    s = _summary(p.stdout)
    names = {"gpu_fp32_pairs_s", "gpu_bf16_cl_compile_pairs_s", "gpu_bf16_vs_fp32"}
    assert set(s) == names | ({"gpu_bf16_cl_pairs_s"} if bf16 else set())
    assert s["gpu_fp32_pairs_s"][1] == 16.0 and s["gpu_bf16_vs_fp32"][1] == 1.5
    assert s["gpu_bf16_cl_compile_pairs_s"] == (0.0, 16.0, "FAIL")
    assert "failed: bf16-cl-compile: RuntimeError: injected failure" in p.stdout
    rows = {r["mode"]: r for r in res["modes"]}
    assert list(rows) == modes
    assert "injected failure" in rows.pop("bf16-cl-compile")["error"]
    for name, r in rows.items():
        assert 0 < r["pairs_s"] < math.inf and "error" not in r
        assert 0 < r["step_s"] < math.inf and 0 < r["tflops"] < math.inf
        assert r["mfu"] is None  # no CPU peak
        assert s[f"gpu_{name.replace('-', '_')}_pairs_s"][0] == pytest.approx(
            r["pairs_s"], abs=0.01
        )
    if bf16:
        ratio = rows["bf16-cl"]["pairs_s"] / rows["fp32"]["pairs_s"]
        assert s["gpu_bf16_vs_fp32"][0] == pytest.approx(ratio, abs=0.01)
    assert res["flops_per_pair_fwd"] > 0 and res["ddp"] is None
    assert "peak unknown" in p.stdout


def test_ddp_over_gloo(tmp_path):
    p, res = _bench(tmp_path, "--modes", "fp32", "--ddp-backend", "gloo", "--ddp-procs", "2",
                    "--peak-tflops", "0.5")  # fmt: skip
    assert p.returncode == 0, p.stdout + p.stderr
    s = _summary(p.stdout)
    assert set(s) == {"gpu_fp32_pairs_s", "gpu_ddp_scaling"}
    ratio, target, _ = s["gpu_ddp_scaling"]
    assert target == 1.8 and ratio > 0
    d = res["ddp"]
    assert d["world"] == 2 and d["backend"] == "gloo" and d["base_mode"] == "fp32"
    assert d["mfu"] == pytest.approx(d["tflops"] / (2 * 0.5))  # against both processes' peak
    assert d["pairs_s"] > 0 and ratio == pytest.approx(
        d["pairs_s"] / res["modes"][0]["pairs_s"], abs=0.01
    )


def test_sigterm_still_prints_the_summary(tmp_path):
    out = tmp_path / "gpu.json"
    cmd = [sys.executable, "bench/train.py", "--gpu", *TINY, "--steps", "100000",
           "--modes", "fp32,bf16-cl", "--json", str(out)]  # fmt: skip
    p = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, text=True)
    for line in p.stdout:  # the modes start after the model's line
        if line.startswith("PoseConvGRU width"):
            break
    time.sleep(1.0)
    p.send_signal(signal.SIGTERM)
    stdout = p.stdout.read()
    assert p.wait(timeout=60) == 1
    s = _summary(stdout)
    assert s["gpu_fp32_pairs_s"] == (0.0, 16.0, "FAIL") and s["gpu_bf16_cl_pairs_s"][2] == "FAIL"
    res = json.loads(out.read_text())
    assert res["interrupted"] and all("SIGTERM" in r["error"] for r in res["modes"])


def test_peaks_and_modes():
    sys.path.insert(0, str(ROOT / "bench"))
    import train_gpu

    assert train_gpu.peaks_for("NVIDIA H100 80GB HBM3")[1] == {
        "bf16": 989.4,
        "tf32": 494.7,
        "fp32": 67.0,
    }
    assert train_gpu.peaks_for("NVIDIA H200")[1]["bf16"] == 989.4
    assert train_gpu.peaks_for("NVIDIA H100 PCIe")[1]["bf16"] == 756.0
    assert train_gpu.peaks_for("NVIDIA A100-SXM4-80GB")[1] == {
        "bf16": 312.0,
        "tf32": 156.0,
        "fp32": 19.5,
    }
    assert train_gpu.peaks_for("Some GPU")[1] == {}
    m = train_gpu.Mode.parse("bf16-cl-compile")
    assert (m.precision, m.channels_last, m.compile) == ("bf16", True, True)
    with pytest.raises(ValueError, match="unknown mode 'fp16': a precision"):
        train_gpu.Mode.parse("fp16")
    cpu = torch.device("cpu")
    assert train_gpu.peak_table(cpu, "bf16=100,fp32=10")[1] == {"bf16": 100.0, "fp32": 10.0}


def test_gpu_sh_parses():
    subprocess.run(["bash", "-n", str(ROOT / "bench" / "gpu.sh")], check=True)


def test_the_gpu_bench_trains_with_the_trainers_optimizer(monkeypatch):
    """bench/train_gpu.py builds its optimizer with trainer.schedule.make_optimizer (one piece of
    code for the idea), and its fallback for a python without the config's dependencies holds
    the trainer's own defaults."""
    import dataclasses
    import types

    sys.path.insert(0, str(ROOT / "bench"))
    import train_gpu

    from trainer.config import OptimConfig
    from trainer.schedule import make_optimizer

    fields = ("lr", "amsgrad", "weight_decay", "beta", "grad_clip")
    real = train_gpu._optim()
    assert isinstance(real, OptimConfig)
    monkeypatch.setitem(sys.modules, "trainer.config", None)  # `import` now raises ImportError
    fallback = train_gpu._optim()
    assert isinstance(fallback, types.SimpleNamespace)
    assert {f: getattr(fallback, f) for f in fields} == {
        f: v for f, v in dataclasses.asdict(real).items() if f in fields
    }
    opt = make_optimizer(torch.nn.Linear(2, 2), fallback)
    assert opt.defaults["amsgrad"] is True and opt.defaults["fused"] is True
