"""The preset schema: one frozen dataclass per TOML section, each validating its own values."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

from ..errors import UserError
from ..masks import LANE_BN_ROWS

PACK_BUCKETS = ("auto", "on", "off")   # model.pack_buckets

__all__ = ["ConfigError", "DataConfig", "ModelConfig", "LLMConfig", "TrainConfig", "EvalConfig",
           "Config", "CONFIG_DIR"]

CONFIG_DIR = Path(__file__).resolve().parents[2] / "configs"


class ConfigError(UserError, ValueError):
    """A preset or override that does not fit the schema; `key` names the field when known."""

    def __init__(self, message: str, key: str | None = None):
        super().__init__(message)
        self.key = key


def _finite(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def _require(section: str, obj, rule: str, *names: str) -> None:
    """Checks fields of a config section: rule "positive" (> 0), "nonnegative" (>= 0),
    "unit" (in [0, 1]) or "dropout" (in [0, 1)); every number finite, tuples entry-wise."""
    tests = {"positive": (lambda v: v > 0, "> 0"), "nonnegative": (lambda v: v >= 0, ">= 0"),
             "unit": (lambda v: 0 <= v <= 1, "in [0, 1]"),
             "dropout": (lambda v: 0 <= v < 1, "in [0, 1)")}
    ok, text = tests[rule]
    for name in names:
        value = getattr(obj, name)
        for v in (value if isinstance(value, tuple) else (value,)):
            if not (_finite(v) and ok(v)):
                raise ConfigError(f"{section}.{name} must be {text}"
                                  f"{'' if _finite(v) else ' and finite'}, got "
                                  f"{list(value) if isinstance(value, tuple) else value!r}",
                                  key=name)


@dataclasses.dataclass(frozen=True)
class DataConfig:
    """Data pipeline settings (UPSTREAM_SPEC A).

    Attributes:
      history_steps: T, history steps per sub-scene (30 continuous, 50 independent).
      future_steps: F, prediction horizon in steps (60 = 6 s).
      split_points: sub-scene split points s; the current step of a sub-scene is s - 1.
      observed_steps: steps observed in the AV2 scenario (test split holds only these).
      total_steps: time slots per scenario (observed + future).
      step_seconds: sampling period.
      lane_points: P, centreline points per lane segment (compute_midpoint_line).
      agent_radius: candidate agents must be within this distance of the focal agent (m).
      lane_box: half-size of the axis-aligned box that keeps lane points (m).
      outlier_distance: agents farther than this from every kept lane point are dropped (m).
      agent_bucket: padded agent count N is rounded up to a multiple of this.
      lane_bucket: padded lane count M is rounded up to a multiple of this.
      batch_size: per-process batch size for training.
      num_workers: background loader threads.
      prefetch: batches prepared ahead of the consumer.
    """

    history_steps: int = 30
    future_steps: int = 60
    split_points: tuple[int, ...] = (30, 40, 50)
    observed_steps: int = 50
    total_steps: int = 110
    step_seconds: float = 0.1
    lane_points: int = 20
    agent_radius: float = 150.0
    lane_box: float = 150.0
    outlier_distance: float = 5.0
    agent_bucket: int = 8
    lane_bucket: int = 16
    batch_size: int = 32
    num_workers: int = 2
    prefetch: int = 2

    def __post_init__(self):
        if not self.split_points:
            raise ConfigError("data.split_points must not be empty", key="split_points")
        if list(self.split_points) != sorted(self.split_points):
            raise ConfigError(f"data.split_points must be increasing, got {list(self.split_points)}")
        if self.split_points[-1] != self.observed_steps:
            raise ConfigError(
                f"data.split_points must end at data.observed_steps={self.observed_steps}, "
                f"got {list(self.split_points)}")
        if self.history_steps > self.split_points[0]:
            raise ConfigError(
                f"data.history_steps={self.history_steps} exceeds the first split point "
                f"{self.split_points[0]}")
        if self.split_points[-1] + self.future_steps > self.total_steps:
            raise ConfigError("data.split_points[-1] + data.future_steps exceeds data.total_steps")
        _require("data", self, "positive", "agent_bucket", "lane_bucket", "batch_size",
                 "lane_points", "history_steps", "future_steps", "split_points",
                 "observed_steps", "total_steps", "step_seconds", "agent_radius", "lane_box",
                 "outlier_distance", "prefetch")
        _require("data", self, "nonnegative", "num_workers")

    @property
    def num_frames(self) -> int:
        """G, the number of sub-scenes per scenario."""
        return len(self.split_points)


@dataclasses.dataclass(frozen=True)
class ModelConfig:
    """Network settings (UPSTREAM_SPEC B).

    Attributes:
      embed_dim: D, token width.
      num_heads: heads of encoder and interaction attention.
      mlp_ratio: MLP hidden = mlp_ratio * D in encoder and interaction blocks.
      encoder_depth: number of encoder blocks after token assembly.
      num_modes: K, predicted modes.
      drop_path: maximum drop-path rate (linspace over blocks).
      dropout: MLP / projection dropout.
      attn_dropout: dropout on attention probabilities.
      attention_bias: q/k/v/out biases in encoder and interaction attention (RealMotion: true,
        RealMotionPanGu: false). The agent encoder's attention always has biases.
      agent_attention: "neighborhood" (NATTEN window rule as a banded mask) or "full".
      agent_dims, agent_depths, agent_heads, agent_kernels: the agent encoder pyramid.
      agent_mlp_ratio: MLP ratio in the agent encoder.
      agent_drop_path: maximum drop-path rate in the agent encoder.
      agent_in_chans: agent encoder input channels [dx, dy, dspeed, valid].
      lane_in_chans: lane encoder input channels [x - cx, y - cy, valid].
      num_actor_types: rows of actor_type_embed (combined AV2 type).
      scene_stream: the scene context stream (SC).
      trajectory_stream: the agent trajectory stream (AT).
      interaction_blocks: blocks per InteractionModule.
      pose_frequencies: NeRF frequencies 2^0 .. 2^(n-1) in the stream pose encoding.
      pose_dim: size of the pose vector [dt, dtheta, dx, dy].
      ln_eps: LayerNorm epsilon.
      bn_momentum: BatchNorm momentum in the torch convention (new = (1-m) old + m batch).
      bn_eps: BatchNorm epsilon.
      lane_bn_rows: which lane slots the lane encoder's BatchNorm counts in its training
        statistics. "upstream" (the presets): every slot below the frame's batch maximum of
        real lanes, i.e. the real lanes plus the all-zero padding lanes that upstream's
        per-frame collate adds, whatever `data.lane_bucket` pads beyond that; the train step
        then equals upstream's on any batch. "real": the real lanes only, so that the
        statistics do not depend on which scenes share a batch (not upstream's model).
      pack_encoders: with `fast`, pmtorch encodes only the rows that differ
        (pmtorch.fast.encoders): the agent encoder runs on the valid agents only, as upstream
        does (padded agents get zero features either way), and the lane encoder on the lanes
        with any non-zero input plus one all-zero lane that stands, in the BatchNorm statistics
        and in the output, for every all-zero (padded) lane of the batch. pmjax always encodes
        every slot (its shapes are static).
      fast: run each twin's fast implementations (pmjax/fast/, pmtorch/fast/) in place of the
        reference modules they stand in for; false runs the reference tree alone. Both give the
        same outputs to float32 rounding.
      pack_buckets: "auto" (on an Ascend NPU only), "on" or "off": pmtorch's packed row counts
        (the encoders' rows, the frozen block's tokens) are padded to the smallest of
        `pmcore.batching.pack_sizes` that holds them (padding rows dropped, of weight 0 in the
        statistics), so that a device which compiles its kernels per shape meets a few counts.
    """

    embed_dim: int = 128
    num_heads: int = 8
    mlp_ratio: float = 4.0
    encoder_depth: int = 4
    num_modes: int = 6
    drop_path: float = 0.2
    dropout: float = 0.2
    attn_dropout: float = 0.2
    attention_bias: bool = False
    agent_attention: str = "full"
    agent_dims: tuple[int, ...] = (32, 64, 128)
    agent_depths: tuple[int, ...] = (2, 2, 2)
    agent_heads: tuple[int, ...] = (2, 4, 8)
    agent_kernels: tuple[int, ...] = (3, 3, 5)
    agent_mlp_ratio: float = 3.0
    agent_drop_path: float = 0.2
    agent_in_chans: int = 4
    lane_in_chans: int = 3
    num_actor_types: int = 4
    scene_stream: bool = True
    trajectory_stream: bool = False
    interaction_blocks: int = 2
    pose_frequencies: int = 6
    pose_dim: int = 4
    ln_eps: float = 1e-5
    bn_momentum: float = 0.1
    bn_eps: float = 1e-5
    lane_bn_rows: str = "upstream"
    pack_encoders: bool = True
    fast: bool = True
    pack_buckets: str = "auto"

    def __post_init__(self):
        _require("model", self, "positive", "embed_dim", "num_heads", "mlp_ratio", "num_modes",
                 "agent_dims", "agent_depths", "agent_heads", "agent_kernels",
                 "agent_mlp_ratio", "agent_in_chans", "lane_in_chans", "num_actor_types",
                 "pose_frequencies", "pose_dim", "ln_eps", "bn_eps")
        _require("model", self, "nonnegative", "encoder_depth", "interaction_blocks")
        _require("model", self, "dropout", "drop_path", "dropout", "attn_dropout",
                 "agent_drop_path")
        _require("model", self, "unit", "bn_momentum")
        if self.lane_bn_rows not in LANE_BN_ROWS:
            raise ConfigError(f"model.lane_bn_rows must be one of {list(LANE_BN_ROWS)}, got "
                              f"{self.lane_bn_rows!r}")
        if self.pack_buckets not in PACK_BUCKETS:
            raise ConfigError(f"model.pack_buckets must be one of {list(PACK_BUCKETS)}, got "
                              f"{self.pack_buckets!r}")
        if self.agent_attention not in ("neighborhood", "full"):
            raise ConfigError(
                f"model.agent_attention must be 'neighborhood' or 'full', got {self.agent_attention!r}")
        n = len(self.agent_dims)
        for name in ("agent_depths", "agent_heads", "agent_kernels"):
            if len(getattr(self, name)) != n:
                raise ConfigError(f"model.{name} must have {n} entries like model.agent_dims")
        if self.agent_dims[-1] != self.embed_dim:
            raise ConfigError("model.agent_dims[-1] must equal model.embed_dim")
        if self.embed_dim % self.num_heads:
            raise ConfigError("model.embed_dim must be divisible by model.num_heads")
        if self.trajectory_stream and not self.scene_stream:
            # Upstream computes the trajectory stream's memory pose with the scene stream's
            # memory; both streams read the same memory, so AT alone is allowed.
            pass


@dataclasses.dataclass(frozen=True)
class LLMConfig:
    """The frozen language-model block (PANGU_LAYER.md 2.6, 4).

    Attributes:
      kind: "none", "pangu" or "llama".
      layers: source layer indices, in order (e.g. [25] or [23, 24, 25]).
      weights: path of a converted weights file (`parity convert pangu|llama`), or "random".
      allow_random: must be true for weights = "random" (the result is not PanguMotion).
      compute_dtype: "float32" (the paper) or "bfloat16" (speed option).
      hidden_size, intermediate_size, num_heads, num_kv_heads, head_dim: layer shape.
      bias: biases on q/k/v/o projections (Pangu: true; LLaMA: false).
      rms_eps: RMSNorm epsilon (Pangu 1e-5, LLaMA 1e-6).
      num_source_layers: layers of the source model (layer indices must be below this).
      pack_tokens: the frozen block computes only the real tokens (packed) instead of the
        padded (B, S) grid (pmtorch: with model.fast): the same outputs, loss and gradients on
        every real token within the parity tolerances (tests/test_pack_tokens.py), 1.4x the train step on batches whose
        grid is 40 % padding (docs/PERFORMANCE.md). The padded rows of the memory differ
        (nothing reads them: they are masked as keys). Default true; false is the padded grid,
        which reproduces upstream's padded rows too (the narrow `tiny` and `demo` presets use
        it: their block is too small for packing to earn its extra compile time).
    """

    kind: str = "pangu"
    layers: tuple[int, ...] = (25,)
    weights: str = ""
    allow_random: bool = False
    compute_dtype: str = "float32"
    hidden_size: int = 1536
    intermediate_size: int = 6144
    num_heads: int = 12
    num_kv_heads: int = 6
    head_dim: int = 128
    bias: bool = True
    rms_eps: float = 1e-5
    num_source_layers: int = 26
    pack_tokens: bool = True

    def __post_init__(self):
        _require("llm", self, "positive", "hidden_size", "intermediate_size", "num_heads",
                 "num_kv_heads", "head_dim", "rms_eps", "num_source_layers")
        if self.kind not in ("none", "pangu", "llama"):
            raise ConfigError(f"llm.kind must be 'none', 'pangu' or 'llama', got {self.kind!r}")
        if self.compute_dtype not in ("float32", "bfloat16"):
            raise ConfigError(
                f"llm.compute_dtype must be 'float32' or 'bfloat16', got {self.compute_dtype!r}")
        if self.kind != "none":
            if not self.layers:
                raise ConfigError("llm.layers must list at least one layer")
            bad = [i for i in self.layers if not 0 <= i < self.num_source_layers]
            if bad:
                raise ConfigError(
                    f"llm.layers {bad} out of range 0..{self.num_source_layers - 1}")
            if self.num_heads * self.head_dim != self.hidden_size:
                raise ConfigError("llm.num_heads * llm.head_dim must equal llm.hidden_size")
            if self.num_heads % self.num_kv_heads:
                raise ConfigError("llm.num_heads must be a multiple of llm.num_kv_heads")
            if self.weights == "random" and not self.allow_random:
                raise ConfigError(
                    'llm.weights = "random" needs llm.allow_random = true '
                    "(random frozen weights are not PanguMotion)")

    @property
    def enabled(self) -> bool:
        return self.kind != "none"


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """Optimisation settings (UPSTREAM_SPEC D).

    Attributes:
      epochs: training epochs (the schedule is stepped per epoch).
      lr, min_lr: peak and final learning rate of the warmup-cosine schedule.
      warmup_ratio: warmup epochs = round(epochs * warmup_ratio).
      weight_decay: AdamW decay of Linear/Conv weights (0 for the rest).
      betas, eps: AdamW moments.
      grad_clip: global L2 norm clip.
      seed: initialisation and data-order seed.
      max_steps: stop after this many steps (0: run all epochs).
      ckpt_every_steps: checkpoint every N steps (0: only per epoch).
      keep_best: checkpoints kept by minADE6.
      log_every: steps between metric log lines.
      eval_every_epochs: validation every N epochs (0: only at the end).
    """

    epochs: int = 80
    lr: float = 1e-3
    min_lr: float = 1e-5
    warmup_ratio: float = 0.167
    weight_decay: float = 0.01
    betas: tuple[float, ...] = (0.9, 0.999)
    eps: float = 1e-8
    grad_clip: float = 5.0
    seed: int = 2333
    max_steps: int = 0
    ckpt_every_steps: int = 0
    keep_best: int = 10
    log_every: int = 10
    eval_every_epochs: int = 1

    def __post_init__(self):
        if self.epochs < 1:
            raise ConfigError(f"train.epochs must be >= 1, got {self.epochs}", key="epochs")
        if len(self.betas) != 2:
            raise ConfigError("train.betas must have two entries", key="betas")
        _require("train", self, "positive", "lr", "eps", "grad_clip")
        _require("train", self, "nonnegative", "min_lr", "weight_decay",
                 "max_steps", "ckpt_every_steps", "keep_best", "log_every", "eval_every_epochs")
        _require("train", self, "unit", "warmup_ratio")
        _require("train", self, "dropout", "betas")
        if self.min_lr > self.lr:
            raise ConfigError(f"train.min_lr={self.min_lr} exceeds train.lr={self.lr}",
                              key="min_lr")


@dataclasses.dataclass(frozen=True)
class EvalConfig:
    """Evaluation settings (UPSTREAM_SPEC E).

    Attributes:
      batch_size: evaluation batch size.
      miss_threshold: endpoint error above which a mode misses (m).
      top_k: the k of minADE@k / minFDE@k.
      plot_scenes: scenes plotted by eval/predict.
    """

    batch_size: int = 32
    miss_threshold: float = 2.0
    top_k: tuple[int, ...] = (1, 6)
    plot_scenes: int = 4

    def __post_init__(self):
        _require("eval", self, "positive", "batch_size", "miss_threshold", "top_k")
        _require("eval", self, "nonnegative", "plot_scenes")


@dataclasses.dataclass(frozen=True)
class Config:
    """A whole preset."""

    name: str = "pangumotion"
    description: str = ""
    data: DataConfig = dataclasses.field(default_factory=DataConfig)
    model: ModelConfig = dataclasses.field(default_factory=ModelConfig)
    llm: LLMConfig = dataclasses.field(default_factory=LLMConfig)
    train: TrainConfig = dataclasses.field(default_factory=TrainConfig)
    eval: EvalConfig = dataclasses.field(default_factory=EvalConfig)

    def __post_init__(self):
        if max(self.eval.top_k) > self.model.num_modes:
            raise ConfigError("eval.top_k may not exceed model.num_modes")

    def replace(self, **sections) -> "Config":
        return dataclasses.replace(self, **sections)
