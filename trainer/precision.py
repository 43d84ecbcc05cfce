"""Which number format a run trains in (``runtime.precision`` = "auto" | "fp32" | "bf16") and
whether its network is compiled (``runtime.compile`` = true | false | "auto").

bf16 pays on a CPU whose matrix instructions take bfloat16 directly: Intel AMX (``amx_bf16``
tiles) or AVX-512 BF16 (``avx512_bf16``, also on AMD Zen 4 and later). There the convolutions
run under ``torch.autocast(bfloat16)`` with channels-last activations and weights (oneDNN's
bf16 kernels want NHWC; bf16 without it gained little, measured in docs/benchmarks.md). On a
CPU without either, bf16 is emulated and slower than fp32, so "auto" trains in fp32 there. On
a GPU "auto" is fp32 as before (set "bf16" explicitly: ``runtime.precision = "bf16"``).

Only the network runs in bf16. Its weights, gradients and optimizer state stay fp32 (autocast
casts a copy for each convolution), and the loss, the metrics and pose composition are fp32
(``core.loss.pose_loss`` takes its prediction as float32).
"""

from __future__ import annotations

import os
import shutil

import torch

PRECISIONS = ("auto", "fp32", "bf16")
COMPILE = (True, False, "auto")


def cpu_bf16_units() -> str | None:
    """The bf16 matrix instructions this CPU reports ("amx_bf16", "avx512_bf16"), or None."""
    cpu = torch.cpu
    if getattr(cpu, "_is_amx_tile_supported", lambda: False)():
        return "amx_bf16"
    if getattr(cpu, "_is_avx512_bf16_supported", lambda: False)():
        return "avx512_bf16"
    return None


def resolve(requested: str, device: torch.device, legacy_bf16: bool = False) -> tuple[str, str]:
    """(the precision to train in, "fp32" or "bf16"; why, for the log). ``legacy_bf16``: the
    old ``runtime.bf16 = true`` switch, which asks for bf16 as "bf16" does."""
    if requested not in PRECISIONS:
        raise ValueError(f"runtime.precision must be one of {PRECISIONS}, got {requested!r}")
    if legacy_bf16 and requested != "fp32":
        return "bf16", "runtime.bf16 = true"
    if requested != "auto":
        return requested, f"runtime.precision = {requested!r}"
    if device.type != "cpu":
        return "fp32", "auto on a GPU: fp32 (set runtime.precision = 'bf16' to use it)"
    units = cpu_bf16_units()
    if units is None:
        return "fp32", "auto: this CPU reports neither amx_bf16 nor avx512_bf16"
    return "bf16", f"auto: this CPU reports {units}"


def cxx_compiler() -> str | None:
    """The C++ compiler inductor's CPU backend would build its kernels with ($CXX, else the
    first of g++, clang++, c++ on PATH), or None."""
    for name in (os.environ.get("CXX"), "g++", "clang++", "c++"):
        found = name and shutil.which(name)
        if found:
            return found
    return None


def resolve_compile(
    requested: bool | str, device: torch.device, world: int = 1
) -> tuple[bool, str]:
    """(whether to ``torch.compile`` the training network; why, for the log). "auto" compiles
    a single-rank run on a CPU where inductor finds a C++ compiler. It leaves the network
    eager on a GPU (inductor there needs Triton, not measured by this project) and under DDP
    (``world`` > 1: DDP splits the graph at its gradient buckets; with 2 ranks x 1 CPU here
    the compiled step ran no faster and compiling took ~3 min): set true to compile anyway."""
    if requested not in COMPILE:
        raise ValueError(f"runtime.compile must be true, false or 'auto', got {requested!r}")
    if requested != "auto":
        return bool(requested), f"runtime.compile = {str(requested).lower()}"
    if device.type != "cpu":
        return False, "auto on a GPU: eager (set runtime.compile = true to compile)"
    if world > 1:
        return False, f"auto with {world} DDP ranks: eager (set runtime.compile = true to compile)"
    cxx = cxx_compiler()
    if cxx is None:
        return False, "auto: no C++ compiler on PATH for inductor (install g++ or set CXX)"
    return True, f"auto: inductor builds its CPU kernels with {cxx}"
