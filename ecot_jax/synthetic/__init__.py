"""The synthetic tabletop world: the project's built-in data, in the real formats.

Procedurally rendered 256x256 scenes (a table, 3-5 coloured named objects, a gripper drawn at
the camera projection of its 3D position, a per-episode jittered pinhole camera) and scripted
pick-and-place episodes, written as real TFDS/RLDS builds of `bridge_orig`,
`fractal20220817_data` and `taco_play`, an ECoT reasoning JSON in the released schema, a
LLaVA-format vision-language set and a tiny tokenizer trained on all of their text.

    root = ensure_synthetic("data/synthetic")        # generates once, then returns at once
    python -m ecot_jax.synthetic --out DIR [--episodes N] [--seed S] [--size small|medium]

The episodes are recordings of the simulator's scripted expert (`ecot_jax.sim.expert` acting in
`ecot_jax.sim.env.TabletopEnv` on training tasks of `ecot_jax.sim.tasks`). This package owns what
makes and knows the world, above `sim` and `data` (which never import it): `reasoning` (the true
reasoning of a state, the reasoning JSON), `schemas` + `rlds_writer` (TFDS builds), `vlm` (LLaVA
rows), `generate` (one whole world), `dagger` (a DAgger round), `masks` (a frame's pixel truth,
for the labelling pipeline's synthetic test backends), `oracle_reasoning` (the true chain forced
into a policy in the closed loop), and here the idempotent, atomic `ensure_synthetic`.
"""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
import uuid
from pathlib import Path

from ecot_jax.fileio import pid_alive as _pid_alive
from ecot_jax.synthetic.layout import GENERATOR_VERSION, MANIFEST, SIZES, WorldSize, resolve_size

__all__ = ["ensure_synthetic", "generate_world", "read_manifest",
           "resolve_size", "ensure_for_config", "ensure_if_synthetic", "SIZES", "WorldSize", "MANIFEST"]


def generate_world(out_dir, *, seed: int = 0, size="small", action_noise: float = 0.0,
                   progress: bool = True) -> dict:
    """Write a complete world into `out_dir` (see `generate.generate_world`)."""
    from ecot_jax.synthetic import generate   # TensorFlow is imported only when generating
    return generate.generate_world(out_dir, seed=seed, size=size, action_noise=action_noise, progress=progress)

_PARTIAL = ".partial-"


def read_manifest(root) -> dict:
    """The manifest of a complete world at `root` (FileNotFoundError naming it otherwise)."""
    path = Path(root) / MANIFEST
    if not path.is_file():
        raise FileNotFoundError(f"{path} does not exist: {root} holds no complete synthetic world; "
                                "create one with ensure_synthetic(root) or "
                                "`python -m ecot_jax.synthetic --out ROOT`")
    with open(path) as f:
        return json.load(f)


def _check_matches(root: Path, manifest: dict, seed, sizes: WorldSize | None, action_noise=None) -> None:
    wanted = {"seed": seed, "sizes": None if sizes is None else dataclasses.asdict(sizes),
              "action_noise": None if action_noise is None else float(action_noise)}
    found = {"seed": manifest.get("seed"), "sizes": manifest.get("sizes"),
             "action_noise": float(manifest.get("options", {}).get("action_noise", 0.0))}
    for key, value in wanted.items():
        if value is not None and value != found[key]:
            raise ValueError(f"{root} already holds a synthetic world with {key}={found[key]}, not the "
                             f"requested {value}; delete {root} or pass the same {key}")


def _remove_stale_partials(root: Path) -> None:
    """Partial worlds left by killed runs (their process is gone) are deleted."""
    prefix = f".{root.name}{_PARTIAL}"
    if not root.parent.is_dir():
        return
    for entry in root.parent.iterdir():
        if entry.name.startswith(prefix):
            pid_text = entry.name[len(prefix):].split("-", 1)[0]
            if pid_text.isdigit() and not _pid_alive(int(pid_text)):
                shutil.rmtree(entry, ignore_errors=True)


def ensure_for_config(data_config):
    """`ensure_synthetic` for a run's `config.data`: its `root`, sized by `synthetic_episodes`; with
    `synthetic_action_noise` K > 0 the world holds `bridge_noisy` recorded at K (a world made
    with another K is an error); 0 asks for no recovery data and accepts a world that has some."""
    episodes = int(data_config.get("synthetic_episodes", 0) or 0)
    vlm_rows = int(data_config.get("synthetic_vlm_rows", 0) or 0)
    action_noise = float(data_config.get("synthetic_action_noise", 0.0) or 0.0)
    size = resolve_size("small", episodes or None, vlm_rows=vlm_rows or None) if episodes or vlm_rows else None
    return ensure_synthetic(data_config.root, size=size, action_noise=action_noise if action_noise > 0 else None)


def ensure_if_synthetic(data_config) -> bool:
    """`ensure_for_config` when `config.data` reads a synthetic mixture (the loader reads the world
    but never makes it); False, doing nothing, for any other mixture."""
    from ecot_jax.data.registry import get_mixture

    if not get_mixture(data_config.mixture).synthetic:
        return False
    ensure_for_config(data_config)
    return True


def ensure_synthetic(root, *, seed: int | None = None, size: str | WorldSize | None = None,
                     action_noise: float | None = None, progress: bool = True):
    """Return `root` holding a complete synthetic world, generating it first if needed.

    Idempotent: a complete world (its manifest exists) is returned untouched; `seed`/`size`/
    `action_noise` given explicitly must match it (ValueError otherwise). A world written by
    another version of the generator is regenerated with its own seed, sizes and options. Atomic: the world is generated
    in a hidden sibling folder and renamed onto `root`, so an interrupted run never leaves a
    half world at `root` (its leftover partial folder is removed by the next call).
    Defaults for a new world: seed 0, size "small".
    """
    root_path = Path(os.path.expanduser(str(root))).absolute()
    sizes = None if size is None else resolve_size(size)
    outdated = None
    if (root_path / MANIFEST).is_file():
        manifest = read_manifest(root_path)
        _check_matches(root_path, manifest, seed, sizes, action_noise)
        if manifest.get("generator_version") == GENERATOR_VERSION:
            return root
        outdated = manifest
        print(f"{root_path} was written by synthetic generator version "
              f"{manifest.get('generator_version')}; regenerating it with version {GENERATOR_VERSION}")
        seed = manifest.get("seed", 0) if seed is None else seed
        sizes = WorldSize(**manifest["sizes"]) if sizes is None else sizes
        if action_noise is None:
            action_noise = manifest.get("options", {}).get("action_noise", 0.0)
    elif root_path.exists() and (not root_path.is_dir() or any(root_path.iterdir())):
        raise FileExistsError(
            f"{root_path} exists but holds no {MANIFEST}, so it is not a synthetic world (an "
            "interrupted generation never leaves files there); delete it or choose another root")
    root_path.parent.mkdir(parents=True, exist_ok=True)
    _remove_stale_partials(root_path)
    tag = f"{os.getpid()}-{uuid.uuid4().hex[:8]}"
    partial = root_path.parent / f".{root_path.name}{_PARTIAL}{tag}"
    try:
        generate_world(str(partial), seed=0 if seed is None else seed,
                       size=sizes if sizes is not None else (size or "small"),
                       action_noise=float(action_noise or 0.0), progress=progress)
        if outdated is not None:
            # Two renames: at every moment `root` is either the old or the new complete world
            # (or, for an instant, absent); the old one is deleted only after the swap.
            retired = root_path.parent / f".{root_path.name}{_PARTIAL}{tag}-old"
            os.rename(root_path, retired)
            os.rename(partial, root_path)
            shutil.rmtree(retired, ignore_errors=True)
        else:
            if root_path.is_dir():
                root_path.rmdir()            # an empty placeholder folder
            os.rename(partial, root_path)
    except OSError:
        if (root_path / MANIFEST).is_file() and \
                read_manifest(root_path).get("generator_version") == GENERATOR_VERSION:
            _check_matches(root_path, read_manifest(root_path), seed, sizes, action_noise)   # another process won
            return root
        raise
    finally:
        if partial.exists():
            shutil.rmtree(partial, ignore_errors=True)
    return root
