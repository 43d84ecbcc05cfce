"""The run configuration: typed dataclasses with the paper's defaults, loaded from TOML.

A run's resolved config is written beside its checkpoints (``config.toml``) and inside every
checkpoint, so any result can be traced to the settings that made it. Unknown keys and values
of the wrong type are rejected with the dotted name of the field to fix.
"""

from __future__ import annotations

import dataclasses
import tomllib
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import tomli_w

from core.camera import Pinhole
from core.errors import PoseConvGRUError, StoreError, unknown_keys
from core.model import ModelConfig
from core.store import augment
from core.store.augment import Range
from core.store.clips import ClipSpec, spec_problem
from core.store.slices import overlapping
from trainer.precision import COMPILE, PRECISIONS

# The paper's split: train 00 01 02 08 09, test 03 04 05 06 07 10.
PAPER_TEST = ["03", "04", "05", "06", "07", "10"]
PAPER_VAL = ["08[3430:4071]"]
"""The paper draws 640 validation pairs from its training sequences; we take them as one
contiguous slice, the last 641 frames of 08 (about 500 m: long enough for the KITTI metric's
100-400 m segments), and train on 08 up to frame 3429."""
PAPER_TRAIN_FIT = ["00", "01", "02", "08[0:3430]", "09"]
"""The paper's training sequences less that validation slice."""


class ConfigError(PoseConvGRUError):
    """A config file or override is invalid; the message names the field."""


@dataclass
class DataConfig:
    store: str = ""
    """Path or pyarrow.fs URI of the clip store."""
    train_sequences: list[str] = field(default_factory=lambda: list(PAPER_TRAIN_FIT))
    """Sequences (or slices, ``NAME[START:STOP]``: see ``core.store.slices``) to train on
    (paper: 00 01 02 08 09, less the validation slice of 08)."""
    val_sequences: list[str] = field(default_factory=lambda: list(PAPER_VAL))
    """Validation: the validation loss, the eval service's per-epoch score and so model
    selection (the best epoch, checkpoint retention) use these only. Drawn from the training
    sequences' worlds but sharing no frame with ``train_sequences`` (checked)."""
    test_sequences: list[str] = field(default_factory=list)
    """Test: scored for the selected epoch in reports, labelled as test, and never used to
    choose anything. The paper's (03-07, 10, ``PAPER_TEST``) is set in configs/paper*.toml; the
    default is none, so a checkpoint of a run made before the split was explicit (its config
    has no test list) loads whatever it trained on."""
    generalisation_sequences: list[str] = field(default_factory=list)
    """Generalisation test: sequences of a world family training never draws from (e.g.
    ``ingest synth --world heldout``, another city, another camera). The eval service scores
    them every epoch beside validation and reports show them, labelled as a generalisation
    test; they never choose an epoch or decide retention."""
    val_unseen_looks: bool = False
    """Refuse to train when a validation sequence was rendered in a look a training sequence
    also has (``ingest synth`` records each sequence's look; a pool shares one look over many
    drives): selection on such validation follows how well the training looks are fitted, not
    how the model carries to a world it never saw. Off, the trainer only warns. Sequences with
    no recorded look (real cameras, the classic world) pass either way."""
    clip_length: int = 11
    """T, frames per clip (the paper's example: T = 11, 10 pairs)."""
    clip_stride: int = 10
    """Frames between clip starts (T-1: consecutive clips share one frame)."""
    max_skip: int = 3
    """Largest random frame-skip factor (the paper's skipping; its maximum is not stated)."""
    hflip_prob: float = 0.5
    """Probability of a horizontal flip per clip."""
    tflip_prob: float = 0.5
    """Probability of a temporal flip per clip."""
    augment: dict[str, Any] = field(default_factory=dict)
    """Strengths of the registered augmentations besides the three above, by field name
    (``core.store.augment``: ``[data.augment] NAME = value``, ``--set data.augment.NAME=value``);
    one not given is off. The clip fields' valid values are ``ClipSpec``'s
    (``core.store.clips.spec_problem``)."""
    num_workers: int = 2
    """DataLoader worker processes decoding images."""
    cache_mb: float = 0.0
    """Keep each process's decoded, resampled training frames in memory up to this many MiB
    (``core.store.clips.FrameCache``): a store that fits is decoded once, not once per epoch.
    0: decode every time (the default; the demo and CPU recipes set it)."""

    def clip_spec(self, camera: Pinhole | None, augmented: bool = True) -> ClipSpec:
        """The clips these settings cut, every frame resampled into ``camera``: with these
        augmentations (training's), or with none (``augmented=False``: validation's). Every
        field of ``ClipSpec`` this config names is passed on by name."""
        shared = {f.name for f in dataclasses.fields(ClipSpec)} & set(_field_types(DataConfig))
        spec = ClipSpec(**{k: getattr(self, k) for k in shared}, camera=camera)
        return spec if augmented else spec.unaugmented()


@dataclass
class OptimConfig:
    lr: float = 1e-4
    """Initial learning rate (paper: 1e-4, AMSGrad)."""
    amsgrad: bool = True
    """Use the AMSGrad variant of Adam (paper)."""
    weight_decay: float = 0.0
    lr_decay_gamma: float = 0.5
    """Multiply the learning rate by this every lr_decay_every epochs ("appropriately reduced")."""
    lr_decay_every: int = 30
    batch_size: int = 4
    """Clips per step (paper: 4 clips of 11 frames = 40 pairs)."""
    beta: float = 0.9
    """Weight of the rotation MSE (paper: beta = 0.9; beta_1 of the "-cons" variants)."""
    beta_reverse: float = 0.999
    """beta_2: weight of the rotation MSE of the time-reversed clip ("-cons" variants; paper
    0.999)."""
    grad_clip: float = 0.0
    """Clip the global gradient norm to this (0: off; the paper does not clip)."""
    schedule: str = "step"
    """Learning-rate schedule after the warm-up: ``"step"`` (times ``lr_decay_gamma`` every
    ``lr_decay_every`` epochs; the paper's "appropriately reduced") or ``"cosine"`` (from ``lr``
    down to ``lr * min_lr_ratio`` at the last epoch)."""
    min_lr_ratio: float = 0.0
    """Floor of the cosine schedule, as a fraction of ``lr``."""
    warmup_steps: int = 0
    """Linear learning-rate warm-up over this many optimizer steps (0: none; the paper: none)."""
    ema_decay: float = 0.0
    """Exponential moving average of the weights (0: off). When on, the averaged weights are the
    ones validated, saved as the checkpoint's ``model`` and so evaluated and exported; the raw
    weights are kept beside them (``train_model``) for resuming."""
    normalise_targets: bool = False
    """Target normalisation: fill ``model.pose_mean`` / ``model.pose_std`` from the training
    set's frame pairs (with the skip and flip augmentations) and weigh each component's error by
    1 / its spread, so beta only balances already comparable rotation and translation terms."""


@dataclass
class ScalingConfig:
    """How many Ray Train workers, and what each gets (``ray.train.ScalingConfig``)."""

    num_workers: int = 1
    """Data-parallel ranks (DDP). ``--workers`` overrides it."""
    use_gpu: bool = False
    """One GPU per worker and NCCL; off: CPU workers and gloo."""
    cpus_per_worker: float = 1.0
    """CPUs Ray reserves per worker (its DataLoader workers run inside that reservation)."""
    resources_per_worker: dict[str, float] = field(default_factory=dict)
    """Custom Ray resources each worker also needs: ``{trainer_slot = 1}`` places at most one
    worker on each node started with ``ray start --resources '{"trainer_slot": 1}'`` (one rank
    per node, or ranks kept off the head)."""
    placement_timeout_s: float = 600.0
    """Seconds to wait for the cluster to place the workers (every worker's resources at
    once) before the run fails with a one-line error saying what it asks and what the cluster
    has; the wait is reported once a minute (``trainer.placement``). 0 waits for ever (an
    autoscaling cluster, or nodes still to join). An ask larger than the whole cluster is said
    before training and waited for too, as nodes may join; a private Ray instance cannot grow,
    so there it fails at once. Not a training setting: it changes no result."""


@dataclass
class CheckpointConfig:
    keep: int = 5
    """The newest checkpoints kept; the best by the eval service's score and the best by
    validation loss are kept besides, and so is any the eval service has yet to score
    (``trainer.loop.apply_retention``). 0 keeps every epoch's."""
    max_failures: int = 2
    """Worker-group failures survived (``FailureConfig``): a dead worker is replaced and the
    group restarts from the last checkpoint."""


@dataclass
class EvalConfig:
    """Scoring each epoch's checkpoint with the KITTI metric while training runs."""

    db: str = ""
    """SQLite database of the eval service; empty: no scoring during training (``evaluate
    serve RUN_DIR`` can still score the run from elsewhere)."""
    sequences: list[str] = field(default_factory=list)
    """Sequences to score; empty: ``data.val_sequences`` and ``data.generalisation_sequences``
    (each labelled with its split in the database: only validation selects)."""
    cpus: float = 0.0
    """CPUs Ray reserves for each scoring task (Ray Train's ValidationConfig). 0 shares the
    training workers' CPUs (a small box whose CPUs training holds); give 1+ (or a GPU node) on a
    cluster so scoring never waits on or slows the training workers."""


@dataclass
class RuntimeConfig:
    """Speed options. ``precision`` picks bf16 where the CPU has bf16 matrix units
    (``trainer.precision``); the others are off by default."""

    precision: str = "auto"
    """"auto" (bf16 on a CPU that reports amx_bf16 or avx512_bf16, else fp32; fp32 on a GPU),
    "fp32" or "bf16": the network's forward pass under ``torch.autocast(bfloat16)``, with
    channels-last on a CPU. Weights, optimizer, loss and metrics stay fp32. The run writes the
    precision it trained in into its config (``config.toml``, every checkpoint)."""
    bf16: bool = False
    """Old name of ``precision = "bf16"`` (kept so configs and checkpoints that set it load)."""
    channels_last: bool = False
    """Keep conv weights and activations in channels-last memory layout (implied by bf16 on a
    CPU)."""
    compile: bool | str = False
    """``torch.compile`` the training network (inductor): true, false or "auto" (on for a
    single-rank CPU run with a C++ compiler on PATH for inductor; off on a GPU and under DDP:
    ``trainer.precision.resolve_compile``). It fuses the ConvGRU's gate arithmetic and the
    bf16 casts between the convolutions (docs/benchmarks.md, "Training"). Costs minutes of
    compiling cold on 2 cores (~150 s of the demo's first epoch: its first step, and once more
    for the epoch's shorter last batch), seconds once cached under /tmp/torchinductor_$USER.
    The run writes what it resolved (true / false) into its config."""
    log_every: int = 10
    """Steps between per-step records in metrics.jsonl and TensorBoard."""
    threads: int = 0
    """``torch.set_num_threads`` in each rank (0: as the process has it; Ray gives 1-CPU workers
    one thread). Another thread count changes the float results' summation order: the way to
    check that a result does not rest on one machine's rounding."""


@dataclass
class TrainConfig:
    model: ModelConfig = field(default_factory=ModelConfig)
    data: DataConfig = field(default_factory=DataConfig)
    optim: OptimConfig = field(default_factory=OptimConfig)
    epochs: int = 90
    """Epochs to train (paper: 90 for PoseConvGRU)."""
    seed: int = 0
    """Seeds the weights, the clip order and every augmentation draw."""
    run_dir: str = "runs/poseconvgru"
    """Where checkpoints, metrics and the resolved config go: a path (absolute under ``ray job
    submit``: the job runs from an unpacked copy of the working directory) or a
    ``pyarrow.fs`` URI (``s3://bucket/runs/gru``; see docs/training.md)."""
    init_from: str = ""
    """A checkpoint (directory or URI) whose matching encoder weights initialise a fresh run:
    the paper's second stage, PoseConvGRU from a trained onlyCNN."""
    scaling: ScalingConfig = field(default_factory=ScalingConfig)
    checkpoint: CheckpointConfig = field(default_factory=CheckpointConfig)
    runtime: RuntimeConfig = field(default_factory=RuntimeConfig)
    eval: EvalConfig = field(default_factory=EvalConfig)


def _field_types(cls) -> dict[str, Any]:
    return typing.get_type_hints(cls)


def _coerce(value: Any, typ: Any, name: str) -> Any:
    origin = typing.get_origin(typ)
    if dataclasses.is_dataclass(typ):
        if not isinstance(value, dict):
            raise ConfigError(f"config field {name} must be a table, got {value!r}")
        return _build(typ, value, name)
    if origin is dict:
        _, inner = typing.get_args(typ)
        if not isinstance(value, dict):
            raise ConfigError(f"config field {name} must be a table, got {value!r}")
        return {str(k): _coerce(v, inner, f"{name}.{k}") for k, v in value.items()}
    if origin is list:
        (inner,) = typing.get_args(typ)
        if not isinstance(value, list):
            raise ConfigError(f"config field {name} must be a list, got {value!r}")
        return [_coerce(v, inner, f"{name}[{i}]") for i, v in enumerate(value)]
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in typing.get_args(typ):
            return None
        options = [t for t in typing.get_args(typ) if t is not type(None)]
        if type(value) in options:  # bool | str: true, false or "auto"
            return value
        typ = options[0]
    if typ is float and isinstance(value, int) and not isinstance(value, bool):
        return float(value)
    if typ in (int, float, str, bool) and (type(value) is not typ):
        raise ConfigError(f"config field {name} must be {typ.__name__}, got {value!r}")
    return value


def _build(cls, values: dict, prefix: str = ""):
    types_ = _field_types(cls)
    msg = unknown_keys(values, types_, f" in [{prefix}]" if prefix else "")
    if msg:
        raise ConfigError(f"config: {msg}")
    kwargs = {k: _coerce(v, types_[k], f"{prefix}.{k}" if prefix else k) for k, v in values.items()}
    if cls is ModelConfig:
        # Only the keys given: unset ones take ModelConfig's defaults, and the camera's default
        # depends on the image size given (not the 1280 x 384 of ModelConfig()).
        return ModelConfig.from_dict(kwargs)
    return cls(**kwargs)


SCHEDULES = ("step", "cosine")


# (field, lowest, highest, what): values outside are refused before any work starts. The clip
# fields (data.clip_length, the augmentations' strengths) are ClipSpec's: core.store.clips
# checks them (spec_problem), for a ClipSpec and for this config alike.
RANGES = (
    ("data.num_workers", 0, None, "DataLoader processes"),
    ("optim.lr", 1e-12, None, "a learning rate"),
    ("optim.weight_decay", 0.0, None, "a weight decay"),
    ("optim.lr_decay_gamma", 1e-12, 1.0, "a decay factor"),
    ("optim.lr_decay_every", 1, None, "epochs"),
    ("optim.batch_size", 1, None, "clips a step"),
    ("optim.beta", 0.0, None, "a loss weight"),
    ("optim.beta_reverse", 0.0, None, "a loss weight"),
    ("optim.grad_clip", 0.0, None, "a gradient norm (0: off)"),
    ("optim.min_lr_ratio", 0.0, 1.0, "a fraction of the learning rate"),
    ("optim.warmup_steps", 0, None, "steps"),
    ("epochs", 0, None, "epochs"),
    ("scaling.num_workers", 1, None, "Ray Train workers"),
    ("scaling.cpus_per_worker", 1e-3, None, "CPUs"),
    ("scaling.placement_timeout_s", 0.0, None, "seconds (0: wait for ever)"),
    ("checkpoint.keep", 0, None, "checkpoints (0: all)"),
    ("checkpoint.max_failures", 0, None, "worker-group failures"),
    ("eval.cpus", 0.0, None, "CPUs"),
    ("runtime.log_every", 1, None, "steps"),
    ("runtime.threads", 0, None, "torch threads (0: torch's default)"),
)


def _check_ranges(cfg: TrainConfig) -> None:
    problem = spec_problem(cfg.data)
    if problem:
        raise ConfigError(f"config field data.{problem}")
    for name, lo, hi, what in RANGES:
        value = cfg
        for part in name.split("."):
            value = getattr(value, part)
        problem = Range(lo, hi, what).problem(value)
        if problem:
            raise ConfigError(f"config field {name} {problem}")


def _coerce_augment(d: DataConfig) -> None:
    """Each ``data.augment`` entry of a registered augmentation as its field's type (that of
    its default: 1 is 1.0 for a probability); an unregistered key is left for
    :func:`_check_ranges` to name."""
    for key, value in d.augment.items():
        aug = augment.by_field(key)
        if aug is not None:
            d.augment[key] = _coerce(value, type(aug.default), f"data.augment.{key}")


def config_from_dict(values: dict) -> TrainConfig:
    cfg = _build(TrainConfig, values)
    _coerce_augment(cfg.data)
    _check_ranges(cfg)
    o = cfg.optim
    if o.schedule not in SCHEDULES:
        raise ConfigError(
            f"config field optim.schedule is {o.schedule!r}; expected one of {SCHEDULES}"
        )
    if not 0.0 <= o.ema_decay < 1.0:
        raise ConfigError(f"config field optim.ema_decay must be in [0, 1), got {o.ema_decay}")
    if cfg.runtime.precision not in PRECISIONS:
        raise ConfigError(
            f"config field runtime.precision is {cfg.runtime.precision!r}; expected one of {PRECISIONS}"
        )
    if cfg.runtime.compile not in COMPILE:
        raise ConfigError(
            f"config field runtime.compile is {cfg.runtime.compile!r}; expected true, false or "
            '"auto"'
        )
    d = cfg.data
    try:
        for a, b, what in (
            (d.train_sequences, d.val_sequences, "validation"),
            (d.train_sequences, d.test_sequences, "test"),
            (d.val_sequences, d.test_sequences, "test"),
            (d.train_sequences, d.generalisation_sequences, "generalisation"),
            (d.val_sequences, d.generalisation_sequences, "generalisation"),
        ):
            clash = overlapping(a, b)
            if clash:
                x, y = clash[0]
                raise ConfigError(
                    f"config: {what} sequence {y} shares frames with {x}; give the split "
                    "disjoint slices, e.g. train 08[0:3430] and validation 08[3430:4071]"
                )
    except StoreError as exc:
        raise ConfigError(f"config field data.*_sequences: {exc}") from None
    if o.warmup_steps < 0 or not 0.0 <= o.min_lr_ratio <= 1.0:
        raise ConfigError(
            "config fields optim.warmup_steps must be >= 0, optim.min_lr_ratio in [0, 1]"
        )
    return cfg


def config_to_dict(cfg: TrainConfig) -> dict:
    out = dataclasses.asdict(cfg)
    out["model"] = cfg.model.to_dict()
    return out


def apply_override(values: dict, assignment: str) -> None:
    """Apply ``section.key=value`` (value parsed as TOML, else taken as a string)."""
    key, sep, raw = assignment.partition("=")
    if not sep:
        raise ConfigError(f"override {assignment!r}: expected key=value, e.g. optim.lr=3e-4")
    try:
        value = tomllib.loads(f"v = {raw}")["v"]
    except tomllib.TOMLDecodeError:
        value = raw
    *parents, leaf = key.strip().split(".")
    node = values
    for p in parents:
        node = node.setdefault(p, {})
    node[leaf] = value


def load_config(path: str | Path | None = None, overrides: list[str] = ()) -> TrainConfig:
    """Paper defaults, then the TOML file, then ``key=value`` overrides, validated together."""
    values: dict = {}
    if path is not None:
        try:
            values = tomllib.loads(Path(path).read_text(encoding="utf-8"))
        except (OSError, tomllib.TOMLDecodeError) as exc:
            raise ConfigError(f"{path}: cannot read config ({exc})") from None
    for assignment in overrides:
        apply_override(values, assignment)
    return config_from_dict(values)


def save_config(cfg: TrainConfig, path: str | Path) -> None:
    Path(path).write_text(tomli_w.dumps(config_to_dict(cfg)), encoding="utf-8")


SPLITS = (
    ("data.train_sequences", lambda c: c.data.train_sequences),
    ("data.val_sequences", lambda c: c.data.val_sequences),
    ("data.test_sequences", lambda c: c.data.test_sequences),
    ("data.generalisation_sequences", lambda c: c.data.generalisation_sequences),
    ("eval.sequences", lambda c: c.eval.sequences),
)


def check_against_store(cfg: TrainConfig, store) -> None:
    """Every sequence (or slice) the config names is in ``store`` (a ``ClipStore``) and within
    its frames, and has the camera calibration its frames are resampled from, and (with
    ``data.val_unseen_looks``) validation shares no look with training: a ConfigError naming
    the field and the nearest stored name, or a CameraError naming the sequence, otherwise.
    Run before any work starts (before Ray: an error no retry can fix must not reach a
    worker)."""
    import difflib

    from core.store.clips import sequence_camera
    from core.store.slices import parse_sequence

    for field_name, get in SPLITS:
        for spec in get(cfg):
            try:
                store.num_frames(spec)
            except StoreError as exc:
                try:
                    name = parse_sequence(spec).name
                except StoreError:
                    name = spec
                near = difflib.get_close_matches(name, store.sequences, n=1, cutoff=0.6)
                hint = f" (did you mean {near[0]!r}?)" if near and near[0] != name else ""
                raise ConfigError(f"config field {field_name}: {spec!r}{hint}: {exc}") from None
            sequence_camera(store, spec)
    from trainer import looks

    problem = looks.problem(store, cfg.data.train_sequences, cfg.data.val_sequences)
    if problem and cfg.data.val_unseen_looks:  # without the flag: a warning, at training
        raise ConfigError(f"config field data.val_unseen_looks: {problem}")
