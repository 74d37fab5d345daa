"""Checkpoint directories: orbax steps of params / optimizer state / JSON meta, plus tokenizer and extras.

One layout serves imported OpenVLA checkpoints, training runs and inference (docs/interfaces.md 5):

    DIR/<step>/params     orbax StandardSave pytree
    DIR/<step>/opt_state  (training only)
    DIR/<step>/meta       JSON: model config, prompt_style, chain_layout, norm_stats, step, config, source
    DIR/tokenizer/        Hugging Face tokenizer files
    DIR/extras.npz        Hugging Face tensors the forward never uses (exact export)

Only finalised steps are ever listed or restored: orbax writes a step into a temporary directory and
renames it when complete, so a step left half-written by a kill is invisible. Example:

>>> ckpt = Checkpointer(tmp_path)
>>> ckpt.save(0, {"w": np.zeros(3, np.float32)}, {"prompt_style": "pure"})
True
>>> step, params, opt_state, meta = ckpt.restore()
>>> step, params["w"].shape, opt_state, meta["prompt_style"]
(0, (3,), None, 'pure')
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import shutil
import tempfile
from pathlib import Path
from typing import Any

import jax
import ml_dtypes
import numpy as np
import orbax.checkpoint as ocp

from ecot_jax.fileio import atomic_path

TOKENIZER_DIRNAME = "tokenizer"
EXTRAS_FILENAME = "extras.npz"
# npz cannot describe ml_dtypes (bfloat16 etc.): such arrays are stored as same-width unsigned ints,
# with their real dtype names under this key.
_EXTRAS_DTYPES_KEY = "__dtypes__.json"
# Files a Hugging Face tokenizer directory may hold; copied verbatim.
TOKENIZER_FILES = (
    "tokenizer.json",
    "tokenizer_config.json",
    "special_tokens_map.json",
    "added_tokens.json",
    "tokenizer.model",
    "chat_template.jinja",
)
_ITEMS = ("params", "opt_state", "meta")


class Checkpointer:
    """Saves and restores steps of one checkpoint directory.

    `max_to_keep` bounds the number of steps kept (oldest deleted first), `keep_every` exempts every
    step that is a multiple of it from deletion, `async_save` makes `save` return while the arrays
    are still being written (call `wait()` before reading them back or exiting).
    """

    def __init__(self, directory: str | os.PathLike, *, max_to_keep: int | None = None,
                 keep_every: int | None = None, async_save: bool = False):
        self.directory = Path(directory).absolute()
        options = ocp.CheckpointManagerOptions(
            max_to_keep=max_to_keep,
            keep_period=keep_every,
            enable_async_checkpointing=async_save,
            create=True,
        )
        self._async = async_save
        self._manager = ocp.CheckpointManager(self.directory, options=options, item_names=_ITEMS)

    # ---------------------------------------------------------------- steps
    def save(self, step: int, params: Any, meta: dict, opt_state: Any = None, force: bool = False,
             copy_host_arrays: bool = True) -> bool:
        """Writes `step`; returns False when the manager's save policy skipped it (never when `force`).

        Orbax deep-copies numpy (host) arrays before writing them, so that an async save never sees
        later changes. `copy_host_arrays=False` (synchronous saves only) writes them in place: the
        importer's disk-backed 7B stacks would otherwise be copied into RAM whole.
        """
        meta = dict(meta)
        meta["step"] = int(step)
        _check_json(meta)
        items = {"params": ocp.args.StandardSave(params), "meta": ocp.args.JsonSave(meta)}
        if opt_state is not None:
            items["opt_state"] = ocp.args.StandardSave(opt_state)
        if copy_host_arrays:
            return bool(self._manager.save(int(step), args=ocp.args.Composite(**items), force=force))
        if self._async:
            raise ValueError("Checkpointer.save: copy_host_arrays=False needs a synchronous Checkpointer (async_save=False)")
        default = ocp.type_handlers.get_type_handler(np.ndarray)
        with _quiet_absl():  # orbax logs a warning for every handler override
            ocp.type_handlers.register_type_handler(np.ndarray, ocp.type_handlers.NumpyHandler(deepcopy_host_arrays=False),
                                                    override=True)
        try:
            return bool(self._manager.save(int(step), args=ocp.args.Composite(**items), force=force))
        finally:
            with _quiet_absl():
                ocp.type_handlers.register_type_handler(np.ndarray, default, override=True)

    def restore(self, step: int | None = None, *, params_target: Any = None,
                opt_state_target: Any = None) -> tuple[int, Any, Any, dict]:
        """Returns `(step, params, opt_state | None, meta)` of `step` (default: the latest).

        Targets are pytrees of `jax.ShapeDtypeStruct` (with shardings for a sharded restore, and a
        dtype to cast to); without a target arrays come back as they were saved (numpy arrays for
        numpy input).
        """
        self.wait()
        if step is None:
            step = self.latest_step()
            if step is None:
                raise FileNotFoundError(f"no complete checkpoint step in {self.directory}; "
                                        "import one with `python -m ecot_jax.hf import` or train first")
        elif step not in self.all_steps():
            raise FileNotFoundError(f"step {step} is not a complete checkpoint in {self.directory}; "
                                    f"complete steps: {self.all_steps()}")
        step_dir = self.directory / str(step)
        items = {"params": ocp.args.StandardRestore(params_target), "meta": ocp.args.JsonRestore()}
        has_opt_state = (step_dir / "opt_state").is_dir()
        if opt_state_target is not None and not has_opt_state:
            raise FileNotFoundError(f"{step_dir} has no opt_state (an imported checkpoint has none); "
                                    "restore without opt_state_target and initialise the optimizer")
        if has_opt_state and opt_state_target is not None:
            items["opt_state"] = ocp.args.StandardRestore(opt_state_target)
        restored = self._manager.restore(step, args=ocp.args.Composite(**items))
        opt_state = restored["opt_state"] if "opt_state" in items else None
        return step, restored["params"], opt_state, dict(restored["meta"])

    def read_meta(self, step: int | None = None) -> dict:
        """Only the JSON meta of `step` (default: the latest), without reading any array."""
        self.wait()
        step = self.latest_step() if step is None else step
        if step is None or step not in self.all_steps():
            raise FileNotFoundError(f"no complete checkpoint step {step} in {self.directory}; complete steps: {self.all_steps()}")
        return dict(self._manager.restore(step, args=ocp.args.Composite(meta=ocp.args.JsonRestore()))["meta"])

    def restore_params_subset(self, step: int, target: Any) -> Any:
        """Only the leaves named by `target` (a sub-tree of the saved params whose leaves give the dtype
        to cast to, e.g. `jax.ShapeDtypeStruct`s), as numpy arrays: lets the exporter read a 7B
        checkpoint one stacked leaf at a time."""
        self.wait()
        if step not in self.all_steps():
            raise FileNotFoundError(f"step {step} is not a complete checkpoint in {self.directory}; complete steps: {self.all_steps()}")
        restore_args = jax.tree.map(lambda x: ocp.RestoreArgs(restore_type=np.ndarray, dtype=x.dtype), target)
        with ocp.PyTreeCheckpointer() as reader:
            return reader.restore(self.directory / str(step) / "params",
                                  args=ocp.args.PyTreeRestore(item=target, restore_args=restore_args, partial_restore=True))

    def latest_step(self) -> int | None:
        return self._manager.latest_step()

    def all_steps(self) -> list[int]:
        return sorted(self._manager.all_steps())

    def wait(self) -> None:
        """Blocks until an async save has been finalised."""
        self._manager.wait_until_finished()

    def close(self) -> None:
        self._manager.close()

    def __enter__(self) -> "Checkpointer":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # ---------------------------------------------------------------- tokenizer
    @property
    def tokenizer_dir(self) -> Path:
        return self.directory / TOKENIZER_DIRNAME

    def save_tokenizer(self, source: str | os.PathLike | Any) -> Path:
        """Stores a tokenizer: a directory of Hugging Face tokenizer files, or a tokenizer object
        with `save_pretrained`. Replaces any previous one atomically."""
        staging = Path(tempfile.mkdtemp(prefix=".tokenizer-tmp-", dir=self.directory))
        try:
            if hasattr(source, "save_pretrained"):
                source.save_pretrained(str(staging))
            else:
                source = Path(source)
                found = [name for name in TOKENIZER_FILES if (source / name).is_file()]
                if "tokenizer.json" not in found and "tokenizer.model" not in found:
                    raise FileNotFoundError(f"no tokenizer in {source}: expected tokenizer.json or tokenizer.model "
                                            f"(Hugging Face tokenizer files: {list(TOKENIZER_FILES)})")
                for name in found:
                    shutil.copy2(source / name, staging / name)
            old = None
            if self.tokenizer_dir.exists():
                old = self.tokenizer_dir.with_name(f".tokenizer-old-{os.getpid()}")
                os.replace(self.tokenizer_dir, old)
            os.replace(staging, self.tokenizer_dir)
            if old is not None:
                shutil.rmtree(old)
        finally:
            if staging.exists():
                shutil.rmtree(staging)
        return self.tokenizer_dir

    # ---------------------------------------------------------------- extras
    @property
    def extras_path(self) -> Path:
        return self.directory / EXTRAS_FILENAME

    def save_extras(self, extras: dict[str, np.ndarray]) -> Path:
        """Writes `{name: array}` to extras.npz (temp file + rename), keeping every dtype bit-exact."""
        arrays, dtypes = {}, {}
        for name, array in extras.items():
            array = np.asarray(array)
            if array.dtype.kind == "V" or array.dtype.type in _ML_DTYPES:
                dtypes[name] = array.dtype.name
                array = array.view(f"u{array.dtype.itemsize}")
            arrays[name] = array
        arrays[_EXTRAS_DTYPES_KEY] = np.frombuffer(json.dumps(dtypes).encode(), np.uint8)
        with atomic_path(self.extras_path) as tmp, open(tmp, "wb") as f:  # a file object: no ".npz" appended
            np.savez(f, **arrays)
        return self.extras_path

    def load_extras(self) -> dict[str, np.ndarray]:
        """The saved extras, or {} when the directory has none (e.g. a model trained from scratch)."""
        if not self.extras_path.exists():
            return {}
        with np.load(self.extras_path) as npz:
            dtypes = json.loads(npz[_EXTRAS_DTYPES_KEY].tobytes().decode())
            out = {}
            for name in npz.files:
                if name == _EXTRAS_DTYPES_KEY:
                    continue
                array = npz[name]
                out[name] = array.view(np.dtype(dtypes[name])) if name in dtypes else array
        return out


_ML_DTYPES = {np.dtype(getattr(ml_dtypes, name)).type
              for name in ("bfloat16", "float8_e4m3fn", "float8_e5m2", "int4", "uint4")}


@contextlib.contextmanager
def _quiet_absl():
    logger = logging.getLogger("absl")
    level = logger.level
    logger.setLevel(logging.ERROR)
    try:
        yield
    finally:
        logger.setLevel(level)


def _check_json(meta: dict) -> None:
    try:
        json.dumps(meta, allow_nan=True)
    except TypeError as error:
        raise TypeError(f"checkpoint meta must be JSON-serialisable (plain dicts, lists, numbers, strings): {error}") from error


def load_checkpoint(directory: str | os.PathLike, step: int | None = None, *,
                    params_target: Any = None) -> tuple[Any, dict]:
    """`(params, meta)` of `step` (default: latest) of a checkpoint directory."""
    directory = Path(directory)
    if not directory.is_dir():
        raise FileNotFoundError(f"checkpoint directory {directory} does not exist")
    with Checkpointer(directory) as ckpt:
        _, params, _, meta = ckpt.restore(step, params_target=params_target)
    return params, meta
