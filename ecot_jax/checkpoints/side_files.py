"""The files beside a checkpoint's steps: the Hugging Face tokenizer directory and `extras.npz`.

Owns their names and their atomic writes. `extras.npz` holds the Hugging Face tensors the forward
never uses (so an export is exact), every dtype bit-exact: npz cannot describe ml_dtypes
(bfloat16 etc.), so such arrays are stored as same-width unsigned ints with their dtype names
beside them. Example:

>>> import tempfile, ml_dtypes
>>> path = Path(tempfile.mkdtemp()) / EXTRAS_FILENAME
>>> _ = save_extras(path, {"w": np.ones(2, ml_dtypes.bfloat16)})
>>> load_extras(path)["w"].dtype.name
'bfloat16'
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
from pathlib import Path
from typing import Any

import ml_dtypes
import numpy as np

from ecot_jax.fileio import atomic_path

TOKENIZER_DIRNAME = "tokenizer"
EXTRAS_FILENAME = "extras.npz"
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
ML_DTYPES = {np.dtype(getattr(ml_dtypes, name)).type
             for name in ("bfloat16", "float8_e4m3fn", "float8_e5m2", "int4", "uint4")}


def save_tokenizer(target: Path, source: str | os.PathLike | Any) -> Path:
    """Store a tokenizer at `target`: a directory of Hugging Face tokenizer files, or a tokenizer
    object with `save_pretrained`. Replaces any previous one atomically (staged beside it)."""
    target = Path(target)
    staging = Path(tempfile.mkdtemp(prefix=".tokenizer-tmp-", dir=target.parent))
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
        if target.exists():
            old = target.with_name(f".tokenizer-old-{os.getpid()}")
            os.replace(target, old)
        os.replace(staging, target)
        if old is not None:
            shutil.rmtree(old)
    finally:
        if staging.exists():
            shutil.rmtree(staging)
    return target


def save_extras(path: Path, extras: dict[str, np.ndarray]) -> Path:
    """Write `{name: array}` to `path` (temp file + rename), keeping every dtype bit-exact."""
    arrays, dtypes = {}, {}
    for name, array in extras.items():
        array = np.asarray(array)
        if array.dtype.kind == "V" or array.dtype.type in ML_DTYPES:
            dtypes[name] = array.dtype.name
            array = array.view(f"u{array.dtype.itemsize}")
        arrays[name] = array
    arrays[_EXTRAS_DTYPES_KEY] = np.frombuffer(json.dumps(dtypes).encode(), np.uint8)
    with atomic_path(path) as tmp, open(tmp, "wb") as f:  # a file object: no ".npz" appended
        np.savez(f, **arrays)
    return Path(path)


def load_extras(path: Path) -> dict[str, np.ndarray]:
    """The extras saved at `path`, or {} when there are none (e.g. a model trained from scratch)."""
    if not Path(path).exists():
        return {}
    with np.load(path) as npz:
        dtypes = json.loads(npz[_EXTRAS_DTYPES_KEY].tobytes().decode())
        return {name: npz[name].view(np.dtype(dtypes[name])) if name in dtypes else npz[name]
                for name in npz.files if name != _EXTRAS_DTYPES_KEY}
