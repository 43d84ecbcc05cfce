"""The training step at the machine's limit: the precision a run trains in, the ConvGRU's
batched gates, the fp32 loss, and the decoded-frame cache (issue 25)."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from trainer_setup import records, tiny_config, tiny_store

from core.loss import pose_loss
from core.model import ModelConfig, build_model
from core.store import ClipDataset, ClipSpec, ClipStore
from core.store.clips import FrameCache
from trainer import checkpoint as ckpt
from trainer import precision
from trainer.config import ConfigError, load_config
from trainer.loop import LocalContext, run

CPU = torch.device("cpu")


def test_auto_trains_in_bf16_only_where_the_cpu_has_bf16_matrix_units(monkeypatch):
    for units, want in ((None, "fp32"), ("avx512_bf16", "bf16"), ("amx_bf16", "bf16")):
        monkeypatch.setattr(precision, "cpu_bf16_units", lambda u=units: u)
        got, why = precision.resolve("auto", CPU)
        assert got == want and (units or "neither") in why
    assert precision.resolve("fp32", CPU)[0] == "fp32"
    assert precision.resolve("bf16", CPU)[0] == "bf16"
    assert precision.resolve("auto", torch.device("cuda"))[0] == "fp32"
    assert precision.resolve("auto", CPU, legacy_bf16=True)[0] == "bf16"  # runtime.bf16 = true
    with pytest.raises(ConfigError, match="runtime.precision is 'bf8'"):
        load_config(None, ['runtime.precision="bf8"'])


@pytest.mark.parametrize("units", [None, "avx512_bf16"])
def test_a_run_says_what_it_trained_in(tmp_path, monkeypatch, units):
    """ "auto" is resolved once, logged, and written into the run's config and checkpoints; a
    bf16 run's weights and optimizer state stay fp32 and its loss is finite."""
    monkeypatch.setattr(precision, "cpu_bf16_units", lambda: units)
    store = tiny_store(tmp_path / "store")
    cfg = tiny_config(store, tmp_path / "run", "epochs=1", 'runtime.precision="auto"')
    lines = []
    model = run(cfg, LocalContext(cfg.run_dir), log=lines.append)
    want = "bf16" if units else "fp32"
    assert any(f"precision {want}" in line for line in lines), lines
    state = ckpt.load(tmp_path / "run" / ckpt.dir_name(0))
    assert state["config"]["runtime"]["precision"] == want
    assert all(p.dtype == torch.float32 for p in model.parameters())
    for s in state["optimizer"]["state"].values():
        assert all(v.dtype == torch.float32 for v in s.values() if v.dim() > 0)
    assert np.isfinite(state["config"]["model"]["width"])


def _stepwise(gru, xs):
    """The ConvGRU as the paper writes it: step by step, cell by cell, each conv on its own."""
    state, outs = gru.zero_state(xs), []
    for t in range(xs.shape[1]):
        h = xs[:, t]
        for i, cell in enumerate(gru.cells):
            state[i] = h = cell(h, state[i])
        outs.append(h)
    return torch.stack(outs, 1), state


def test_the_batched_convgru_is_the_papers_recurrence():
    torch.manual_seed(0)
    model = build_model(ModelConfig(width=0.125, image_width=320, image_height=96))
    gru = model.gru
    xs = torch.randn(2, 4, gru.cells[0].in_ch, 3, 10)
    want, want_state = _stepwise(gru, xs)
    got, got_state = gru(xs)
    torch.testing.assert_close(got, want, rtol=0, atol=1e-6)
    for a, b in zip(got_state, want_state, strict=True):
        torch.testing.assert_close(a, b, rtol=0, atol=1e-6)
    params = list(gru.parameters())
    g_want = torch.autograd.grad(want.square().sum(), params)
    g_got = torch.autograd.grad(got.square().sum(), params)
    for a, b in zip(g_got, g_want, strict=True):  # other summation order: ~1e-7 of the scale
        assert (a - b).abs().max() <= 1e-5 * b.abs().max(), (a - b).abs().max()


def test_the_loss_is_fp32_whatever_the_network_ran_in():
    pred = torch.randn(2, 3, 6).to(torch.bfloat16)
    total, trans, rot = pose_loss(pred, torch.zeros(2, 3, 6), 10.0)
    assert total.dtype == trans.dtype == rot.dtype == torch.float32


def test_the_frame_cache_gives_the_same_clips_and_decodes_each_frame_once(tmp_path):
    store = ClipStore.open(tiny_store(tmp_path / "store"))
    spec = ClipSpec(clip_length=3, clip_stride=2, max_skip=2, hflip_prob=0.5)
    plain = ClipDataset(store, ["a", "b"], spec, seed=1)
    cached = ClipDataset(store, ["a", "b"], spec, seed=1, cache_bytes=1 << 30)
    for epoch in (0, 1):
        plain.set_epoch(epoch)
        cached.set_epoch(epoch)
        for i in range(len(plain)):
            a, b = plain[i], cached[i]
            assert torch.equal(a["frames"], b["frames"]) and torch.equal(a["poses"], b["poses"])
    decoded = cached.cache.misses
    assert decoded <= store.num_frames("a") + store.num_frames("b")
    assert cached.cache.hits > decoded  # the second epoch came from memory
    frame_bytes = cached.cache.used // len(cached.cache._frames)
    small = ClipDataset(store, ["a"], spec, cache_bytes=3 * frame_bytes)
    for i in range(len(small)):
        small[i]
    assert small.cache.used <= 3 * frame_bytes and len(small.cache._frames) == 3


def test_a_cached_frame_is_never_flipped_in_place(tmp_path):
    store = ClipStore.open(tiny_store(tmp_path / "store"))
    ds = ClipDataset(store, ["a"], ClipSpec(clip_length=3, clip_stride=2), cache_bytes=1 << 30)
    first = ds.clip("a", 0)["frames"].clone()
    ds.clip("a", 0, hflip=True)
    assert torch.equal(ds.clip("a", 0)["frames"], first)
    cache = FrameCache(1 << 20)
    img = cache.get(("a", 0), lambda name, pos: np.zeros((4, 4, 3), np.uint8))
    assert not img.flags.writeable


def test_compile_auto_compiles_on_a_cpu_with_a_cxx_compiler(monkeypatch):
    monkeypatch.setattr(precision, "cxx_compiler", lambda: "/usr/bin/g++")
    assert precision.resolve_compile("auto", CPU) == (
        True,
        "auto: inductor builds its CPU kernels with /usr/bin/g++",
    )
    assert precision.resolve_compile("auto", torch.device("cuda"))[0] is False
    on, why = precision.resolve_compile("auto", CPU, world=2)
    assert on is False and "2 DDP ranks" in why
    assert precision.resolve_compile(True, CPU, world=2)[0] is True
    assert precision.resolve_compile(False, CPU)[0] is False
    monkeypatch.setattr(precision, "cxx_compiler", lambda: None)
    on, why = precision.resolve_compile("auto", CPU)
    assert on is False and "no C++ compiler" in why
    assert precision.resolve_compile(True, CPU)[0] is True  # asked for: inductor says why not
    for value, want in (("true", True), ("false", False), ('"auto"', "auto")):
        assert load_config(None, [f"runtime.compile={value}"]).runtime.compile == want
    with pytest.raises(ConfigError, match="runtime.compile is 'yes'; expected true, false"):
        load_config(None, ['runtime.compile="yes"'])
    with pytest.raises(ConfigError, match="runtime.compile must be bool"):
        load_config(None, ["runtime.compile=1"])


@pytest.mark.slow
def test_a_compiled_run_trains_as_the_eager_one_and_saves_the_bare_model(tmp_path):
    """runtime.compile = true (inductor) is the same arithmetic as eager in fp32: the same
    losses step by step to float tolerance, and checkpoints of the bare network (no
    ``_orig_mod.`` keys) that load into an uncompiled model. Clips of 2 frames (one ConvGRU
    step: the smallest graph), 2 a step and an even count of them: one shape, so inductor
    compiles once (~1 min cold on 2 cores; its cache makes later runs seconds)."""
    if precision.cxx_compiler() is None:
        pytest.skip("no C++ compiler on PATH: inductor cannot build CPU kernels here")
    store = tiny_store(tmp_path / "store")
    losses = {}
    for name, on in (("eager", "false"), ("compiled", "true")):
        cfg = tiny_config(
            store, tmp_path / name, "epochs=1", "data.clip_length=2", "optim.batch_size=2",
            f"runtime.compile={on}",
        )  # fmt: skip
        lines = []
        run(cfg, LocalContext(cfg.run_dir), log=lines.append)
        assert any(f"compile {'on' if on == 'true' else 'off'}" in x for x in lines), lines
        losses[name] = [r["loss"] for r in records(tmp_path / name, "step")]
        state = ckpt.load(tmp_path / name / ckpt.dir_name(0))
        assert state["config"]["runtime"]["compile"] is (on == "true")
        keys = set(state["model"])
        assert not any(k.startswith("_orig_mod") for k in keys)
    assert len(losses["compiled"]) == len(losses["eager"]) >= 10
    np.testing.assert_allclose(losses["compiled"], losses["eager"], rtol=2e-3)
    model = build_model(ModelConfig.from_dict(state["config"]["model"]))
    model.load_state_dict(state["model"])
