"""Model sizes: the frozen, JSON round-trippable configs of the towers, the LLM and the whole VLA.

Owns the named sizes (`tiny`, `tiny_fast`, `mini`, `mini16`, `small`, `7b`) and the validation of every size. Example:

>>> cfg = get_model_config("7b")
>>> cfg.dino.run_depth, cfg.siglip.run_depth, cfg.llm.head_dim
(23, 26, 128)
>>> VLAConfig.from_dict(json.loads(json.dumps(cfg.to_dict()))) == cfg
True
"""

from __future__ import annotations

import dataclasses
import json  # noqa: F401  (used in the docstring example)
from typing import Any

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
SIGLIP_MEAN = (0.5, 0.5, 0.5)
SIGLIP_STD = (0.5, 0.5, 0.5)

DTYPES = ("float32", "bfloat16", "float16")
# "none" turns remat off; the others name `jax.checkpoint_policies` members.
REMAT_POLICIES = ("nothing_saveable", "dots_saveable", "everything_saveable", "none")


def _check(condition: bool, message: str) -> None:
    if not condition:
        raise ValueError(message)


def _from_dict(cls, d: dict[str, Any], tuple_fields: tuple[str, ...] = ()):
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(d) - names)
    _check(not unknown, f"{cls.__name__}.from_dict: unknown keys {unknown}; known keys are {sorted(names)}")
    kwargs = dict(d)
    for name in tuple_fields:
        if name in kwargs:
            kwargs[name] = tuple(kwargs[name])
    return cls(**kwargs)


@dataclasses.dataclass(frozen=True)
class ViTConfig:
    """One vision tower (DINOv2-with-registers or SigLIP, timm layout)."""

    width: int
    depth: int  # blocks in the checkpoint
    num_heads: int
    mlp_dim: int
    patch_size: int = 14
    image_size: int = 224
    num_registers: int = 0
    class_token: bool = False
    layer_scale: bool = False
    feature_block: int = -2  # python-style index of the block whose output is the feature
    norm_eps: float = 1e-6
    mean: tuple[float, float, float] = SIGLIP_MEAN
    std: tuple[float, float, float] = SIGLIP_STD

    def __post_init__(self):
        _check(self.width % self.num_heads == 0, f"ViTConfig: width {self.width} is not divisible by num_heads {self.num_heads}")
        _check(self.image_size % self.patch_size == 0,
               f"ViTConfig: image_size {self.image_size} is not a multiple of patch_size {self.patch_size}")
        _check(-self.depth <= self.feature_block < self.depth,
               f"ViTConfig: feature_block {self.feature_block} is outside the {self.depth} blocks")
        _check(len(self.mean) == 3 and len(self.std) == 3, f"ViTConfig: mean/std need 3 channels, got {self.mean}, {self.std}")
        _check(self.num_registers >= 0, f"ViTConfig: num_registers must be >= 0, got {self.num_registers}")

    @property
    def run_depth(self) -> int:
        """Blocks actually created and run: those up to and including `feature_block`."""
        return self.feature_block % self.depth + 1

    @property
    def num_patches(self) -> int:
        return (self.image_size // self.patch_size) ** 2

    @property
    def num_prefix_tokens(self) -> int:
        return int(self.class_token) + self.num_registers

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["mean"], d["std"] = list(self.mean), list(self.std)
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "ViTConfig":
        return _from_dict(cls, d, tuple_fields=("mean", "std"))


@dataclasses.dataclass(frozen=True)
class LlamaConfig:
    """Llama decoder. `vocab_size` counts embedding rows including padding (OpenVLA: 32064)."""

    vocab_size: int
    width: int
    depth: int
    num_heads: int
    num_kv_heads: int
    mlp_dim: int
    norm_eps: float = 1e-5
    rope_theta: float = 10000.0
    # LoRA adapters (ecot_jax/models/lora.py); rank 0 = none. Targets name Llama linear layers.
    lora_rank: int = 0
    lora_alpha: float = 16.0
    lora_dropout: float = 0.0
    lora_targets: tuple[str, ...] = ()

    def __post_init__(self):
        _check(self.width % self.num_heads == 0, f"LlamaConfig: width {self.width} is not divisible by num_heads {self.num_heads}")
        _check(self.lora_rank >= 0, f"LlamaConfig: lora_rank must be >= 0, got {self.lora_rank}")
        _check(0.0 <= self.lora_dropout < 1.0, f"LlamaConfig: lora_dropout must be in [0, 1), got {self.lora_dropout}")
        _check(self.lora_rank == 0 or bool(self.lora_targets),
               f"LlamaConfig: lora_rank {self.lora_rank} needs lora_targets (e.g. the 7 linear layers)")
        _check(self.num_heads % self.num_kv_heads == 0,
               f"LlamaConfig: num_heads {self.num_heads} is not a multiple of num_kv_heads {self.num_kv_heads}")
        _check(self.head_dim % 2 == 0, f"LlamaConfig: head_dim {self.head_dim} must be even for rotary embeddings")

    @property
    def head_dim(self) -> int:
        return self.width // self.num_heads

    def without_lora(self) -> "LlamaConfig":
        return dataclasses.replace(self, lora_rank=0, lora_targets=())

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["lora_targets"] = list(self.lora_targets)
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "LlamaConfig":
        return _from_dict(cls, d, tuple_fields=("lora_targets",))


@dataclasses.dataclass(frozen=True)
class VLAConfig:
    """The whole OpenVLA-style model: towers (either may be None, not both), projector, LLM."""

    dino: ViTConfig | None
    siglip: ViTConfig | None
    llm: LlamaConfig
    dtype: str = "bfloat16"  # compute dtype
    param_dtype: str = "float32"
    remat_policy: str = "nothing_saveable"
    base_vocab_size: int = 32000
    pad_token_id: int = 32000
    bos_token_id: int = 1
    eos_token_id: int = 2

    def __post_init__(self):
        _check(self.dino is not None or self.siglip is not None, "VLAConfig: needs at least one vision tower (dino or siglip)")
        if self.dino is not None and self.siglip is not None:
            _check(self.dino.num_patches == self.siglip.num_patches,
                   f"VLAConfig: towers disagree on patches: dino {self.dino.num_patches}, siglip {self.siglip.num_patches}")
            _check(self.dino.image_size == self.siglip.image_size,
                   f"VLAConfig: towers disagree on image_size: {self.dino.image_size} vs {self.siglip.image_size}")
        _check(self.dtype in DTYPES, f"VLAConfig: dtype {self.dtype!r} is not one of {DTYPES}")
        _check(self.param_dtype in DTYPES, f"VLAConfig: param_dtype {self.param_dtype!r} is not one of {DTYPES}")
        _check(self.remat_policy in REMAT_POLICIES, f"VLAConfig: remat_policy {self.remat_policy!r} is not one of {REMAT_POLICIES}")
        _check(self.base_vocab_size <= self.llm.vocab_size,
               f"VLAConfig: base_vocab_size {self.base_vocab_size} exceeds the {self.llm.vocab_size} embedding rows")
        for name in ("pad_token_id", "bos_token_id", "eos_token_id"):
            value = getattr(self, name)
            _check(0 <= value < self.llm.vocab_size, f"VLAConfig: {name} {value} is outside the {self.llm.vocab_size} embedding rows")

    @property
    def towers(self) -> tuple[ViTConfig, ...]:
        """Present towers in feature-concatenation order (DINOv2 first, then SigLIP)."""
        return tuple(t for t in (self.dino, self.siglip) if t is not None)

    @property
    def num_patches(self) -> int:
        return self.towers[0].num_patches

    @property
    def image_size(self) -> int:
        return self.towers[0].image_size

    @property
    def vision_width(self) -> int:
        return sum(t.width for t in self.towers)

    def replace(self, **changes) -> "VLAConfig":
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict[str, Any]:
        d = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        d["dino"] = None if self.dino is None else self.dino.to_dict()
        d["siglip"] = None if self.siglip is None else self.siglip.to_dict()
        d["llm"] = self.llm.to_dict()
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "VLAConfig":
        d = dict(d)
        for key in ("dino", "siglip", "llm"):
            _check(key in d, f"VLAConfig.from_dict: missing key {key!r}")
        d["dino"] = None if d["dino"] is None else ViTConfig.from_dict(d["dino"])
        d["siglip"] = None if d["siglip"] is None else ViTConfig.from_dict(d["siglip"])
        d["llm"] = LlamaConfig.from_dict(d["llm"])
        return _from_dict(cls, d)


def _dino(width, depth, num_heads, mlp_dim) -> ViTConfig:
    return ViTConfig(width=width, depth=depth, num_heads=num_heads, mlp_dim=mlp_dim, num_registers=4,
                     class_token=True, layer_scale=True, mean=IMAGENET_MEAN, std=IMAGENET_STD)


def _siglip(width, depth, num_heads, mlp_dim) -> ViTConfig:
    return ViTConfig(width=width, depth=depth, num_heads=num_heads, mlp_dim=mlp_dim, mean=SIGLIP_MEAN, std=SIGLIP_STD)


def _padded_vocab(base_vocab_size: int) -> int:
    """Embedding rows: base vocab + one <PAD>, rounded up to a multiple of 64 (OpenVLA: 32064)."""
    return (base_vocab_size + 1 + 63) // 64 * 64


def _tiny() -> VLAConfig:
    # 224px / patch 14 keeps the real 256 patches: the synthetic data is 224px too.
    return VLAConfig(
        dino=_dino(32, 3, 2, 64),
        siglip=_siglip(32, 3, 2, 64),
        llm=LlamaConfig(vocab_size=_padded_vocab(1024), width=64, depth=2, num_heads=4, num_kv_heads=2, mlp_dim=128),
        base_vocab_size=1024, pad_token_id=1024,
    )


def _tiny_fast() -> VLAConfig:
    # `tiny` on 28-px patches (64 instead of 256): a train step ~2x cheaper, so a 10-minute job
    # gets ~5x the steps. Measured as a main-job candidate (docs/results.md section 2, "candidate
    # A"): it memorised the default world without generalising, so the main job keeps `tiny`.
    cfg = _tiny()
    return cfg.replace(dino=dataclasses.replace(cfg.dino, patch_size=28),
                       siglip=dataclasses.replace(cfg.siglip, patch_size=28))


def _mini() -> VLAConfig:
    # The closed-loop recipe's model (configs/closed_loop_recipe.py, docs/results.md section 1): an LLM twice
    # as wide and deep as `tiny`, 64-wide towers on 28-px patches. 64 patches instead of 256 make a
    # train step ~2x cheaper at the same text length, which buys steps on a 2-core CPU; the
    # tabletop objects still span one or more patches at 224 px.
    return VLAConfig(
        dino=dataclasses.replace(_dino(64, 3, 2, 128), patch_size=28),
        siglip=dataclasses.replace(_siglip(64, 3, 2, 128), patch_size=28),
        llm=LlamaConfig(vocab_size=_padded_vocab(1024), width=128, depth=4, num_heads=4, num_kv_heads=4, mlp_dim=352),
        base_vocab_size=1024, pad_token_id=1024,
    )


def _mini16() -> VLAConfig:
    # `mini` on 56-px patches: 16 image tokens instead of 64, so the LLM searches a quarter as many
    # for the object an answer names, and a robot row's sequence is ~45% shorter. Each token then
    # stands for 15 cm of the workspace and must carry where things are inside it (the vision
    # stage's per-cell targets). The candidate for a base that learns to look within a CPU budget
    # (docs/results.md, "The mini-OpenVLA base").
    cfg = _mini()
    return cfg.replace(dino=dataclasses.replace(cfg.dino, patch_size=56),
                       siglip=dataclasses.replace(cfg.siglip, patch_size=56))


def _small() -> VLAConfig:
    # CPU benchmarks: big enough that matmuls dominate, small enough for seconds per step.
    return VLAConfig(
        dino=_dino(192, 4, 3, 768),
        siglip=_siglip(192, 4, 3, 768),
        llm=LlamaConfig(vocab_size=_padded_vocab(32000), width=512, depth=4, num_heads=8, num_kv_heads=8, mlp_dim=1376),
    )


def _openvla_7b() -> VLAConfig:
    return VLAConfig(
        dino=_dino(1024, 24, 16, 4096),
        siglip=_siglip(1152, 27, 16, 4304),
        llm=LlamaConfig(vocab_size=32064, width=4096, depth=32, num_heads=32, num_kv_heads=32, mlp_dim=11008),
    )


MODEL_SIZES = {"tiny": _tiny, "tiny_fast": _tiny_fast, "mini": _mini, "mini16": _mini16, "small": _small, "7b": _openvla_7b}


def get_model_config(name: str) -> VLAConfig:
    """`tiny` (tests, 0.3M params), `tiny_fast` (`tiny` on 64 patches), `mini` (the closed-loop recipe, 1.7M), `mini16` (`mini` on 16 patches), `small` (CPU benchmarks) or `7b` (exact OpenVLA-7B)."""
    if name not in MODEL_SIZES:
        raise ValueError(f"unknown model size {name!r}; choose one of {sorted(MODEL_SIZES)}")
    return MODEL_SIZES[name]()
