"""Generates one complete synthetic world into a directory (see `ensure_synthetic` for the
idempotent, atomic entry point). Owns the random streams and the layout (docs/interfaces.md
section 4); cameras come from `ecot_jax.sim.cameras`, tasks (respecting the held-out splits of
`ecot_jax.sim.splits`) from `ecot_jax.sim.tasks`:

    tfds/bridge_orig/1.0.0/  tfds/fractal20220817_data/0.1.0/  tfds/taco_play/0.1.0/
    embodied_features_bridge.json   vlm/llava_synthetic.json   vlm/images/   tokenizer/
    manifest.json   (seed, sizes, splits; written last)

Every dataset draws from its own stream spawned from the seed, so the world is a deterministic
function of (seed, sizes) and resizing one dataset leaves the others unchanged.
"""

from __future__ import annotations

import dataclasses
import json
import os
from typing import Callable

import numpy as np
import tensorflow_datasets as tfds
from tqdm.auto import tqdm

from ecot_jax.synthetic import schemas
from ecot_jax.synthetic.layout import (DATASET_VERSIONS, EPISODES_PER_FILE, FILE_PREFIXES,
                                            GENERATOR_VERSION, MANIFEST, NOISY_DATASET, REASONING_JSONS,
                                            WorldSize, resolve_size)
from ecot_jax.synthetic.reasoning import chain_corpus, episode_record
from ecot_jax.sim.render import render_view, visible_boxes
from ecot_jax.synthetic.rlds_writer import write_tfds
from ecot_jax.synthetic.vlm import row_texts, vlm_rows
from ecot_jax.sim.cameras import (bridge_main_camera, camera_rng as _camera_rng, fractal_camera,
                                  taco_static_camera, taco_wrist_camera)
from ecot_jax.sim.env import TabletopEnv, episode_cameras
from ecot_jax.sim.world import Camera
from ecot_jax.sim.expert import Episode, record_episode
from ecot_jax.sim.tasks import sample_task


def _tokenizer_corpus(records: dict, instructions: list[str], vlm_texts: list[str]) -> list[str]:
    """What the tiny tokenizer learns from: the chains and prompts exactly as training will
    format them (so tags and templates become whole pieces), plus the VLM text."""
    from ecot_jax.text.chains import build_chain
    from ecot_jax.text.prompts import PROMPT_STYLES, PromptBuilder, robot_question

    texts = list(vlm_texts)
    for episodes in records.values():
        for record in episodes.values():
            texts += chain_corpus(record)
            for step, reasoning in record["reasoning"].items():
                texts.append(build_chain(reasoning, record["features"], int(step)) + " ACTION:")
    for instruction in instructions:
        for style in PROMPT_STYLES:
            builder = PromptBuilder(style)
            builder.add_turn("human", robot_question(instruction))
            texts.append(builder.get_prompt())
    return texts + [str(i) for i in range(256)]


def _split_counts(total: int, held_out: str) -> dict[str, int]:
    held = max(1, total // 8) if total >= 3 else 0
    return {"train": total - held, held_out: held} if held else {"train": total}


_DATASET_CODES = {"bridge_orig": 1, "fractal20220817_data": 2, "taco_play": 3, NOISY_DATASET: 4,
                  "bridge_dagger": 5}


def episode_seed(seed: int, dataset: str, index: int) -> int:
    """The simulator seed (cameras, start pose, expert choices) of a recorded episode."""
    return int(np.random.SeedSequence([seed, _DATASET_CODES[dataset], index]).generate_state(1)[0])


def _episodes(rng, count: int, seed: int, dataset: str, action_noise: float = 0.0) -> list[Episode]:
    """`count` expert episodes on training tasks, recorded in the simulator (no rendering); with
    `action_noise` the env executes the expert's actions plus noise (`sim.expert.record_episode`)."""
    env = TabletopEnv(view="train", render=False)
    return [record_episode(env, episode_seed(seed, dataset, index), sample_task(rng, "training"),
                           action_noise=action_noise)
            for index in range(count)]


def bridge_file_key(index: int, dataset: str = "bridge_orig") -> tuple[str, int]:
    """`(file_path, episode_id)` of the Bridge-schema episode at position `index` of `dataset`."""
    return f"{FILE_PREFIXES[dataset]}/scene_{index // EPISODES_PER_FILE:04d}.npy", index % EPISODES_PER_FILE


def bridge_episode_table(manifest: dict) -> dict[tuple[str, str], tuple[Episode, Camera]]:
    """Every bridge_orig episode of the world a manifest describes, re-recorded from its seed, with
    its main camera: `{(file_path, episode_id): (episode, camera)}` (the labelling pipeline's
    synthetic test backends read the world's ground truth through this)."""
    seed, count = int(manifest["seed"]), int(manifest["sizes"]["bridge_episodes"])
    bridge_rng = np.random.default_rng(np.random.SeedSequence(seed).spawn(4)[0])
    table = {}
    for index, episode in enumerate(_episodes(bridge_rng, count, seed, "bridge_orig")):
        file_path, episode_id = bridge_file_key(index)
        table[(file_path, str(episode_id))] = (episode, episode_cameras(episode.seed, episode.view)[0])
    return table


def _bridge_examples(seed, episodes, first_index: int, records: dict, texts: list, tick,
                     dataset: str = "bridge_orig", moves=None):
    """The TFDS examples of Bridge-schema `episodes`, their reasoning records added to `records`;
    `moves` (optional, one list per episode) overrides the movement primitives of the states."""
    moves = iter(moves) if moves is not None else None
    for offset, episode in enumerate(episodes):
        index = first_index + offset
        main, side = episode_cameras(episode.seed, episode.view)    # the env's own cameras
        image_0, image_1, boxes = [], [], []
        for t in range(episode.num_steps):
            objects, gripper = episode.objects_at(t), episode.gripper_at(t)
            view = render_view(main, objects, gripper, labels=True)
            image_0.append(view.image)
            boxes.append(visible_boxes(view.labels, view.silhouette_area, objects))
            image_1.append(render_view(side, objects, gripper).image)
        file_path, episode_id = bridge_file_key(index, dataset)
        record = episode_record(episode, file_path=file_path, episode_id=episode_id,
                                gripper_pixels=main.project(episode.poses[:, :3]),
                                bboxes=boxes, caption=episode.scene.describe(),
                                moves=None if moves is None else next(moves))
        records.setdefault(file_path, {})[str(episode_id)] = record
        texts.append(episode.instruction)
        tick()
        yield schemas.bridge_example(episode, np.stack(image_0), np.stack(image_1),
                                     file_path=file_path, episode_id=episode_id)


def _fractal_examples(seed, episodes, texts: list, tick):
    for index, episode in enumerate(episodes):
        camera = fractal_camera(_camera_rng(seed, "fractal20220817_data", index))
        images = np.stack([render_view(camera, episode.objects_at(t), episode.gripper_at(t)).image
                           for t in range(episode.num_steps)])
        texts.append(schemas.fractal_instruction(episode))
        tick()
        yield schemas.fractal_example(episode, images)


def _taco_examples(seed, episodes, first_index: int, texts: list, tick):
    for offset, episode in enumerate(episodes):
        static = taco_static_camera(_camera_rng(seed, "taco_play", first_index + offset))
        rgb_static, depth_static, rgb_wrist, depth_wrist = [], [], [], []
        for t in range(episode.num_steps):
            objects = episode.objects_at(t)
            view = render_view(static, objects, episode.gripper_at(t), depth=True)
            wrist = render_view(taco_wrist_camera(episode.states[t]), objects, None, depth=True)
            rgb_static.append(view.image)
            depth_static.append(view.depth)
            rgb_wrist.append(wrist.image)
            depth_wrist.append(wrist.depth)
        texts.append(episode.instruction)
        tick()
        yield schemas.taco_example(episode, np.stack(rgb_static), np.stack(rgb_wrist),
                                   np.stack(depth_static), np.stack(depth_wrist))


def _split(items: list, counts: dict[str, int]) -> dict[str, list]:
    out, start = {}, 0
    for name, count in counts.items():
        out[name] = items[start:start + count]
        start += count
    return out


def generate_world(out_dir: str, *, seed: int = 0, size: str | WorldSize = "small",
                   action_noise: float = 0.0, progress: bool = True) -> dict:
    """Write a complete world into `out_dir` (created; must not hold one already) and return
    its manifest. Deterministic in (seed, size, action_noise). With `action_noise` K > 0 the world
    also holds `bridge_noisy`: as many training episodes as bridge_orig's train split, recorded
    while the env executes the expert's action plus noise of K x the full step, each step labelled
    with the expert's clean action (DART), with its own reasoning JSON."""
    if not action_noise >= 0.0:
        raise ValueError(f"action_noise must be >= 0 (a multiple of the expert's full step); got {action_noise}")
    sizes = resolve_size(size)
    os.makedirs(out_dir, exist_ok=True)
    if os.path.exists(os.path.join(out_dir, MANIFEST)):
        raise FileExistsError(f"{out_dir} already holds a synthetic world ({MANIFEST})")
    streams = [np.random.default_rng(s) for s in np.random.SeedSequence(seed).spawn(4)]
    bridge_rng, fractal_rng, taco_rng, vlm_rng = streams
    total = sizes.bridge_episodes + sizes.fractal_episodes + sizes.taco_episodes + sizes.vlm_rows
    bar = tqdm(total=total, desc="synthetic world", unit="item", disable=not progress)
    tick: Callable[[], None] = lambda: bar.update(1)
    tfds.disable_progress_bar()    # our bar covers the TFDS writes
    data_dir = os.path.join(out_dir, "tfds")
    texts: list[str] = []
    splits: dict[str, dict[str, int]] = {}

    bridge_counts = _split_counts(sizes.bridge_episodes, "val")
    bridge_eps = _split(_episodes(bridge_rng, sizes.bridge_episodes, seed, "bridge_orig"), bridge_counts)
    records: dict = {}
    bar.set_postfix_str("bridge_orig")
    first = {"train": 0, "val": bridge_counts["train"]}
    write_tfds("bridge_orig", DATASET_VERSIONS["bridge_orig"], schemas.bridge_features(),
               {name: _bridge_examples(seed, eps, first[name], records, texts, tick)
                for name, eps in bridge_eps.items()}, data_dir=data_dir)
    splits["bridge_orig"] = bridge_counts

    bar.set_postfix_str("fractal20220817_data")
    fractal_eps = _episodes(fractal_rng, sizes.fractal_episodes, seed, "fractal20220817_data")
    write_tfds("fractal20220817_data", DATASET_VERSIONS["fractal20220817_data"],
               schemas.fractal_features(), {"train": _fractal_examples(seed, fractal_eps, texts, tick)},
               data_dir=data_dir)
    splits["fractal20220817_data"] = {"train": sizes.fractal_episodes}

    bar.set_postfix_str("taco_play")
    taco_counts = _split_counts(sizes.taco_episodes, "test")
    taco_eps = _split(_episodes(taco_rng, sizes.taco_episodes, seed, "taco_play"), taco_counts)
    taco_first = {"train": 0, "test": taco_counts["train"]}
    write_tfds("taco_play", DATASET_VERSIONS["taco_play"], schemas.taco_features(),
               {name: _taco_examples(seed, eps, taco_first[name], texts, tick)
                for name, eps in taco_eps.items()}, data_dir=data_dir)
    splits["taco_play"] = taco_counts

    with open(os.path.join(out_dir, REASONING_JSONS["bridge_orig"]), "w") as f:
        json.dump(records, f)
    made_by = {"bridge_orig": {"policy": "expert", "action_noise": 0.0},
               "fractal20220817_data": {"policy": "expert", "action_noise": 0.0},
               "taco_play": {"policy": "expert", "action_noise": 0.0}}
    reasoning_files = {"bridge_orig": REASONING_JSONS["bridge_orig"]}

    if action_noise > 0:
        bar.set_postfix_str(NOISY_DATASET)
        noisy_rng = np.random.default_rng(np.random.SeedSequence(seed).spawn(5)[4])
        noisy_eps = _episodes(noisy_rng, bridge_counts["train"], seed, NOISY_DATASET, action_noise)
        noisy_records: dict = {}
        write_tfds(NOISY_DATASET, DATASET_VERSIONS[NOISY_DATASET], schemas.bridge_features(),
                   {"train": _bridge_examples(seed, noisy_eps, 0, noisy_records, texts, lambda: None,
                                              NOISY_DATASET)}, data_dir=data_dir)
        with open(os.path.join(out_dir, REASONING_JSONS[NOISY_DATASET]), "w") as f:
            json.dump(noisy_records, f)
        splits[NOISY_DATASET] = {"train": len(noisy_eps)}
        records = {**records, **noisy_records}           # the tokenizer learns their chains too
        made_by[NOISY_DATASET] = {"policy": "expert", "action_noise": float(action_noise),
                                  "labels": "the expert's clean action at each recorded state",
                                  "successes": int(sum(e.success for e in noisy_eps))}
        reasoning_files[NOISY_DATASET] = REASONING_JSONS[NOISY_DATASET]

    bar.set_postfix_str("vlm")
    vlm_dir = os.path.join(out_dir, "vlm")
    rows = vlm_rows(vlm_rng, sizes.vlm_rows,
                    lambda index: bridge_main_camera(_camera_rng(seed, "vlm", index)),
                    os.path.join(vlm_dir, "images"), on_row=tick)
    with open(os.path.join(vlm_dir, "llava_synthetic.json"), "w") as f:
        json.dump(rows, f, indent=1)
    bar.update(sizes.vlm_rows - sum(1 for r in rows if "image" in r))

    bar.set_postfix_str("tokenizer")
    from ecot_jax.text.tokenizer import train_tiny_tokenizer  # the text layer owns tokenizers
    train_tiny_tokenizer(_tokenizer_corpus(records, texts, row_texts(rows)),
                         os.path.join(out_dir, "tokenizer"), vocab_size=1024)
    bar.close()

    manifest = {
        "generator": "ecot_jax.synthetic", "generator_version": GENERATOR_VERSION,
        "seed": int(seed), "size": size if isinstance(size, str) else "custom",
        "sizes": dataclasses.asdict(sizes), "options": {"action_noise": float(action_noise)},
        "datasets": {name: {"version": DATASET_VERSIONS[name],
                            "path": f"tfds/{name}/{DATASET_VERSIONS[name]}", "splits": counts,
                            "made_by": made_by[name],
                            **({"reasoning_json": reasoning_files[name]} if name in reasoning_files else {})}
                     for name, counts in splits.items()},
        "tfds_data_dir": "tfds", "reasoning_json": "embodied_features_bridge.json",
        "vlm_json": "vlm/llava_synthetic.json", "vlm_image_root": "vlm/images",
        "tokenizer": "tokenizer",
        "pixel_conventions": "gripper_position [u=column, v=row] of the 256x256 image_0; boxes "
                             "[x0, y0, x1, y1] inclusive bounds of the visible pixels",
    }
    with open(os.path.join(out_dir, MANIFEST), "w") as f:
        json.dump(manifest, f, indent=1)
    return manifest
