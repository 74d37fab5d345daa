"""`CheckpointMeta`: what a checkpoint's model was trained with, typed, and what follows from it.

Written by the trainer, the importer and the test fixtures; read by resume, the exporter, the
policy and eval. The JSON form (`to_dict` / `from_dict`) is the `meta` item of each step
(docs/interfaces.md 5); `from_dict` also reads the untyped dicts of earlier checkpoints, whose
`source` was a string for training runs and a dict for imports, and which never stored the
action `normalization` (they were all trained with OpenVLA's `bounds_q99`). Example:

>>> from ecot_jax.models.configs import get_model_config
>>> meta = CheckpointMeta(model=get_model_config("tiny"), prompt_style="pure", chain_layout="none",
...                       norm_stats=None, source=CheckpointSource.training("train.py tiny (random init)"))
>>> meta.has_reasoning, meta.action_tag, meta.normalization, meta.default_max_new_tokens
(False, False, 'bounds_q99', 8)
>>> CheckpointMeta.from_dict(meta.to_dict()) == meta
True
>>> legacy = dict(meta.to_dict(), source="train.py tiny (random init)")
>>> del legacy["normalization"], legacy["meta_version"]
>>> CheckpointMeta.from_dict(legacy).source.kind
'training'
"""

from __future__ import annotations

import dataclasses
import json
from typing import Any, Mapping

from ecot_jax.models.configs import VLAConfig

META_VERSION = 2  # 1: the untyped dict (no version key, no normalization, source str | dict)
SOURCE_KINDS = ("openvla-hf", "training", "other")
NORMALIZATIONS = ("bounds_q99", "normal", "none")  # ecot_jax.data.normalization.NORMALIZATIONS
DEFAULT_NORMALIZATION = "bounds_q99"  # OpenVLA's, and every checkpoint's before it was stored
_REQUIRED = ("model", "prompt_style", "chain_layout")


class CheckpointMetaError(ValueError):
    """A checkpoint's meta is missing a field or holds a value of the wrong kind."""


@dataclasses.dataclass(frozen=True)
class CheckpointSource:
    """Where the weights came from: an OpenVLA Hugging Face import or a training run.

    `kind` is one of SOURCE_KINDS; `description` is a human line; an import also keeps the HF
    `config_json` and the dtypes it was stored in (`dtype`, `dtype_overrides` per HF key), so
    export writes the same file back.
    """

    kind: str
    description: str = ""
    path: str | None = None
    config_json: dict | None = None
    dtype: str | None = None
    dtype_overrides: Mapping[str, str] = dataclasses.field(default_factory=dict)

    def __post_init__(self):
        if self.kind not in SOURCE_KINDS:
            raise CheckpointMetaError(f"checkpoint source kind {self.kind!r} is not one of {SOURCE_KINDS}")

    @classmethod
    def training(cls, description: str) -> "CheckpointSource":
        return cls("training", description)

    @classmethod
    def imported(cls, path: str, config_json: dict, dtype: str, dtype_overrides: Mapping[str, str]) -> "CheckpointSource":
        return cls("openvla-hf", f"imported from {path}", path, dict(config_json), dtype, dict(dtype_overrides))

    @property
    def is_import(self) -> bool:
        return self.kind == "openvla-hf"

    def to_dict(self) -> dict[str, Any]:
        # "format" is the key imports have always used for the kind, so older readers still work.
        return {"format": self.kind, "description": self.description, "path": self.path,
                "config_json": self.config_json, "dtype": self.dtype, "dtype_overrides": dict(self.dtype_overrides)}

    @classmethod
    def from_value(cls, value: Any) -> "CheckpointSource":
        """The typed source of any meta version: a dict (imports, v2) or a string (v1 training runs)."""
        if value is None:
            return cls("other")
        if isinstance(value, str):
            return cls("training" if value.startswith("train.py") else "other", value)
        if not isinstance(value, Mapping):
            raise CheckpointMetaError(f"checkpoint meta 'source' must be a dict or a string, got {type(value).__name__}")
        kind = value.get("format") or "other"
        if kind not in SOURCE_KINDS:
            kind = "other"
        return cls(kind, str(value.get("description") or (f"imported from {value['path']}" if value.get("path") else "")),
                   value.get("path"), value.get("config_json"), value.get("dtype"), dict(value.get("dtype_overrides") or {}))


@dataclasses.dataclass(frozen=True)
class CheckpointMeta:
    """The meaning of a checkpoint's params. `step` is set by `Checkpointer.save`."""

    model: VLAConfig
    prompt_style: str
    chain_layout: str
    norm_stats: dict | None
    source: CheckpointSource
    normalization: str = DEFAULT_NORMALIZATION
    config: dict | None = None  # the training config (ConfigDict as JSON), None for imports
    step: int | None = None

    def __post_init__(self):
        if self.normalization not in NORMALIZATIONS:
            raise CheckpointMetaError(f"checkpoint meta normalization {self.normalization!r} is not one of {NORMALIZATIONS}")

    # -- derived facts -------------------------------------------------------------------------
    @property
    def has_reasoning(self) -> bool:
        """False for action-only checkpoints (layout `none`, OpenVLA's format)."""
        return self.chain_layout != "none"

    @property
    def action_tag(self) -> bool:
        """Whether the chain ends with ` ACTION:` before the action tokens (every reasoning layout)."""
        return self.has_reasoning

    @property
    def training_row_tokens(self) -> int | None:
        """The training run's row length (`config.data.max_tokens`); None for imports and for
        configs that did not record it."""
        value = ((self.config or {}).get("data") or {}).get("max_tokens")
        return int(value) if isinstance(value, (int, float)) and value > 0 else None

    @property
    def default_max_new_tokens(self) -> int:
        """8 (7 actions + EOS) without reasoning. With reasoning: the training row length when
        the run recorded one (no chain it learned was longer, and a 1024-token budget would
        size every step's KV cache several times larger than needed), else 1024 (the
        reference's budget).

        >>> from ecot_jax.models.configs import get_model_config
        >>> meta = CheckpointMeta(get_model_config("tiny"), "pure", "ecot", None, CheckpointSource("other"))
        >>> meta.default_max_new_tokens, meta.replace(config={"data": {"max_tokens": 224}}).default_max_new_tokens
        (1024, 224)
        """
        if not self.has_reasoning:
            return 8
        return self.training_row_tokens or 1024

    def token_batcher(self, tokenizer, max_len: int = 2048):
        """The `TokenBatcher` that formats prompts exactly as this model was trained."""
        from ecot_jax.text.actions import ActionTokenizer
        from ecot_jax.text.batches import TokenBatcher

        return TokenBatcher(tokenizer, max_len, self.prompt_style, ActionTokenizer.for_tokenizer(tokenizer),
                            action_tag=self.action_tag)

    def replace(self, **changes) -> "CheckpointMeta":
        return dataclasses.replace(self, **changes)

    # -- JSON ----------------------------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        """The JSON stored as a step's `meta` (the one place its keys are written)."""
        return {"meta_version": META_VERSION, "model": self.model.to_dict(), "prompt_style": self.prompt_style,
                "chain_layout": self.chain_layout, "normalization": self.normalization,
                "norm_stats": self.norm_stats, "step": self.step, "config": self.config,
                "source": self.source.to_dict()}

    @classmethod
    def from_dict(cls, d: Mapping[str, Any], where: str = "checkpoint") -> "CheckpointMeta":
        """Reads meta of any version; `where` (e.g. the step dir) goes into every error."""
        if not isinstance(d, Mapping):
            raise CheckpointMetaError(f"{where}: meta is not a JSON object")
        missing = [key for key in _REQUIRED if d.get(key) is None]
        if missing:
            raise CheckpointMetaError(f"{where}: meta has no {missing} (keys: {sorted(d)}); re-save it with "
                                      "ecot_jax.checkpoints or re-import it with `python -m ecot_jax.hf import`")
        try:
            model = VLAConfig.from_dict(d["model"])
        except (TypeError, ValueError) as error:
            raise CheckpointMetaError(f"{where}: meta 'model' is not a model config: {error}") from error
        config = d.get("config")
        normalization = d.get("normalization") or _training_normalization(config) or DEFAULT_NORMALIZATION
        step = d.get("step")
        return cls(model=model, prompt_style=str(d["prompt_style"]), chain_layout=str(d["chain_layout"]),
                   norm_stats=d.get("norm_stats"), source=CheckpointSource.from_value(d.get("source")),
                   normalization=str(normalization), config=config, step=None if step is None else int(step))

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), indent=1, allow_nan=True)


def _training_normalization(config: Any) -> str | None:
    """A v1 training run's normalization, when its stored config declared one."""
    if isinstance(config, Mapping) and isinstance(config.get("data"), Mapping):
        value = config["data"].get("normalization")
        return value if isinstance(value, str) else None
    return None
