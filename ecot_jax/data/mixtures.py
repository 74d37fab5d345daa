"""Robot data mixtures: which datasets, at what share, interleaved into one frame stream.

Owns the named mixtures (plain Python data below; `MIXTURES[name]` is the lookup the config
uses), the sampling shares, the exact robot : vision-language split of a global batch, and the
tf.data graph that interleaves per-dataset frames, shuffles them while still encoded and only then
decodes them.

Shares (REFERENCE 4): balanced weights are `w_i * num_transitions_i`, normalised. A pinned dataset
gets exactly its pinned share of robot samples and the others share the remainder in their
balanced proportions::

    sample_shares(BRIDGE_ECOT_MIX, {"bridge_ecot": 100, "fractal": 300}, {})    # .25 / .75
    sample_shares(BRIDGE_ECOT_MIX, {"bridge_ecot": 100, "fractal": 300},
                  {"bridge_ecot": 0.13})                                        # .13 / .87
    batch_split(256, robot_fraction=0.75, num_processes=1)                      # (192, 64)
"""

from __future__ import annotations

import dataclasses
import math
from typing import Mapping, Sequence

import tensorflow as tf


@dataclasses.dataclass(frozen=True)
class MixtureEntry:
    name: str               # the name batches and metrics use (`dataset_id` indexes these)
    rlds_name: str          # the TFDS dataset read
    weight: float
    reasoning: bool = False  # join ECoT reasoning onto its frames (Bridge-ECoT)


@dataclasses.dataclass(frozen=True)
class Mixture:
    name: str
    entries: tuple[MixtureEntry, ...]
    synthetic: bool = False  # read from the generated synthetic world (`ensure_synthetic`)

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(entry.name for entry in self.entries)


def _entries(pairs: Sequence[tuple[str, float]]) -> tuple[MixtureEntry, ...]:
    entries = []
    for name, weight in pairs:
        if name == "bridge_ecot":
            entries.append(MixtureEntry("bridge_ecot", "bridge_orig", weight, reasoning=True))
        else:
            entries.append(MixtureEntry(name, name, weight))
    return tuple(entries)


# openvla/openvla prismatic/vla/datasets/rlds/oxe/mixtures.py ("oxe_magic_soup_plus_minus").
OXE_MAGIC_SOUP_PLUS_MINUS_WEIGHTS: tuple[tuple[str, float], ...] = (
    ("fractal20220817_data", 1.0),
    ("kuka", 0.8341046294),
    ("bridge_orig", 1.0),
    ("taco_play", 2.0),
    ("jaco_play", 1.0),
    ("berkeley_cable_routing", 1.0),
    ("roboturk", 2.0),
    ("viola", 2.0),
    ("berkeley_autolab_ur5", 2.0),
    ("toto", 1.0),
    ("stanford_hydra_dataset_converted_externally_to_rlds", 2.0),
    ("austin_buds_dataset_converted_externally_to_rlds", 1.0),
    ("nyu_franka_play_dataset_converted_externally_to_rlds", 3.0),
    ("furniture_bench_dataset_converted_externally_to_rlds", 0.1),
    ("ucsd_kitchen_dataset_converted_externally_to_rlds", 2.0),
    ("austin_sailor_dataset_converted_externally_to_rlds", 1.0),
    ("austin_sirius_dataset_converted_externally_to_rlds", 1.0),
    ("dlr_edan_shared_control_converted_externally_to_rlds", 1.0),
    ("iamlab_cmu_pickup_insert_converted_externally_to_rlds", 1.0),
    ("utaustin_mutex", 1.0),
    ("berkeley_fanuc_manipulation", 2.0),
    ("cmu_stretch", 1.0),
    ("bc_z", 0.2),
    ("fmb_dataset", 1.0),
    ("dobbe", 0.2),
)

BRIDGE = Mixture("bridge", _entries([("bridge_orig", 1.0)]))
BRIDGE_ECOT = Mixture("bridge_ecot", _entries([("bridge_ecot", 1.0)]))
OXE_MAGIC_SOUP_PLUS_MINUS = Mixture(
    "oxe_magic_soup_plus_minus", _entries(OXE_MAGIC_SOUP_PLUS_MINUS_WEIGHTS)
)
# ECoT's OXE model: the OpenVLA mix with Bridge swapped for Bridge-with-reasoning.
OXE_MAGIC_SOUP_PLUS_MINUS_ECOT = Mixture(
    "oxe_magic_soup_plus_minus_ecot",
    _entries([("bridge_ecot" if name == "bridge_orig" else name, weight)
              for name, weight in OXE_MAGIC_SOUP_PLUS_MINUS_WEIGHTS]),
)
# The tiny configs: the synthetic world's three RLDS schemas, Bridge with its reasoning.
SYNTHETIC_OXE_ECOT = Mixture(
    "synthetic_oxe_ecot",
    _entries([("bridge_ecot", 1.0), ("fractal20220817_data", 1.0), ("taco_play", 1.0)]),
    synthetic=True,
)
SYNTHETIC_BRIDGE_ECOT = Mixture("synthetic_bridge_ecot", BRIDGE_ECOT.entries, synthetic=True)
SYNTHETIC_BRIDGE = Mixture("synthetic_bridge", BRIDGE.entries, synthetic=True)

MIXTURES: dict[str, Mixture] = {
    mixture.name: mixture
    for mixture in (BRIDGE, BRIDGE_ECOT, OXE_MAGIC_SOUP_PLUS_MINUS, OXE_MAGIC_SOUP_PLUS_MINUS_ECOT,
                    SYNTHETIC_OXE_ECOT, SYNTHETIC_BRIDGE_ECOT, SYNTHETIC_BRIDGE)
}


def get_mixture(name: str) -> Mixture:
    if name not in MIXTURES:
        raise KeyError(f"unknown mixture {name!r} (config.data.mixture); known: {sorted(MIXTURES)}")
    return MIXTURES[name]


# ----------------------------------------------------------------------------------- shares
def sample_shares(entries: Sequence[MixtureEntry], num_transitions: Mapping[str, int],
                  pinned_shares: Mapping[str, float], balance: bool = True) -> dict[str, float]:
    """Probability of drawing each entry's frames; sums to 1."""
    names = [entry.name for entry in entries]
    unknown = sorted(set(pinned_shares) - set(names))
    if unknown:
        raise KeyError(f"pinned_shares names {unknown} are not in the mixture {names}")
    pinned_total = sum(pinned_shares.values())
    if any(not 0 < share <= 1 for share in pinned_shares.values()) or pinned_total > 1 + 1e-9:
        raise ValueError(f"pinned_shares {dict(pinned_shares)} must be in (0, 1] and sum to <= 1")
    free = [entry for entry in entries if entry.name not in pinned_shares]
    if free and math.isclose(pinned_total, 1.0):
        raise ValueError(f"pinned_shares {dict(pinned_shares)} sum to 1, leaving nothing for "
                         f"{[entry.name for entry in free]}")
    if not free and not math.isclose(pinned_total, 1.0):
        raise ValueError(f"every dataset is pinned but pinned_shares sum to {pinned_total}, not 1")
    raw = {}
    for entry in free:
        size = num_transitions[entry.name] if balance else 1
        if size <= 0:
            raise ValueError(f"dataset {entry.name!r} has no transitions; drop it from the mixture")
        raw[entry.name] = entry.weight * size
    free_total = sum(raw.values())
    shares = {name: (1.0 - pinned_total) * value / free_total for name, value in raw.items()}
    shares.update(pinned_shares)
    return {name: float(shares[name]) for name in names}


def batch_split(global_batch_size: int, robot_fraction: float, num_processes: int) -> tuple[int, int]:
    """(robot rows, vision-language rows) of ONE host's slice of every global batch, exact."""
    if not 0.0 <= robot_fraction <= 1.0:
        raise ValueError(f"robot_fraction must be in [0, 1] (0.75 = 3 robot : 1 vision-language), "
                         f"got {robot_fraction}")
    if global_batch_size <= 0:
        raise ValueError(f"global_batch_size must be positive, got {global_batch_size}")
    robot_rows = global_batch_size * robot_fraction
    if not math.isclose(robot_rows, round(robot_rows), abs_tol=1e-6):
        raise ValueError(
            f"robot_fraction {robot_fraction} of global_batch_size {global_batch_size} is "
            f"{robot_rows} rows, not a whole number; pick sizes where it is (0.75 x 256 = 192)"
        )
    robot_rows = int(round(robot_rows))
    vlm_rows = global_batch_size - robot_rows
    if robot_rows % num_processes or vlm_rows % num_processes:
        raise ValueError(
            f"{robot_rows} robot + {vlm_rows} vision-language rows per global batch do not divide "
            f"evenly over {num_processes} hosts"
        )
    return robot_rows // num_processes, vlm_rows // num_processes


def allocate_threads(total: int, shares: Sequence[float]) -> list[int]:
    """Split a thread budget over datasets by share, at least one each (Octo / OpenVLA's rule).

    Datasets whose share of the budget is under one thread get exactly one; the rest of the
    budget is split over the others by share (whole parts first, then the largest remainders).
    Example: `allocate_threads(16, [0.13, 0.5, 0.37]) == [2, 8, 6]`. A budget smaller than the
    number of datasets (the reference asserts) gives every dataset one thread.
    """
    if total < len(shares):
        return [1] * len(shares)
    if any(share < 0 for share in shares) or not sum(shares) > 0:
        raise ValueError(f"thread shares must be non-negative with a positive sum, got {list(shares)}")
    weights = [share / sum(shares) for share in shares]
    threads = [0] * len(shares)
    remaining = total
    while True:  # a zero share still gets its one thread (tf.data needs at least one)
        small = [i for i, weight in enumerate(weights) if threads[i] == 0 and weight * remaining < 1]
        if not small:
            break
        for i in small:
            threads[i] += 1
            weights[i] = 0.0
        remaining -= len(small)
        left = sum(weights)
        weights = [weight / left for weight in weights] if left > 0 else weights
    exact = [weight * remaining for weight in weights]
    for i, value in enumerate(exact):
        threads[i] += int(value)
    spare = total - sum(threads)
    by_remainder = sorted(range(len(shares)), key=lambda i: exact[i] - int(exact[i]), reverse=True)
    for i in by_remainder[:spare]:
        threads[i] += 1
    return threads


# ------------------------------------------------------------------------------- interleave
def interleave_frames(frames: Sequence[tf.data.Dataset], shares: Sequence[float], *,
                      seed: int, train: bool) -> tf.data.Dataset:
    """One stream drawing from `frames[i]` with probability `shares[i]` (deterministic in seed).

    Train streams must be infinite (`repeat()`), or the realised shares drift once one runs dry.
    """
    if len(frames) == 1:
        return frames[0]
    return tf.data.Dataset.sample_from_datasets(
        list(frames), weights=[float(s) for s in shares], seed=seed,
        stop_on_empty_dataset=train,
    )


def pipeline_options(num_threads: int, ram_budget_bytes: int) -> tf.data.Options:
    """Deterministic order, a private thread pool and an autotune RAM budget (openvla #4/#39)."""
    options = tf.data.Options()
    options.deterministic = True
    options.threading.private_threadpool_size = max(1, num_threads)
    options.threading.max_intra_op_parallelism = 1
    options.autotune.ram_budget = int(ram_budget_bytes)
    return options


# ------------------------------------------------------------------------------- the stream
ROBOT_FIELDS = ("image", "language_instruction", "action", "raw_step", "timestep", "file_path",
                "episode_id", "dataset_id")


def _frame_fields(dataset_id: int):
    """Keeps what the loader needs, in one structure for every dataset (interleaving needs it)."""

    def select(frame: dict) -> dict:
        episode_id = frame["episode_id"]
        if episode_id.dtype != tf.string:
            episode_id = tf.strings.as_string(episode_id)
        return {
            "image": frame["observation"]["image_primary"],
            "language_instruction": frame["task"]["language_instruction"],
            "action": tf.cast(frame["action"], tf.float32),
            "raw_step": tf.cast(frame["raw_step"], tf.int64),
            # Position after standardisation dropped frames: only for the reference's join.
            "timestep": tf.cast(frame["observation"]["timestep"], tf.int64),
            "file_path": tf.cast(frame["file_path"], tf.string),
            "episode_id": episode_id,
            "dataset_id": tf.constant(dataset_id, tf.int32),
        }

    return select


def make_robot_frames(mixture: Mixture, tfds_dir: str, *, train: bool, seed: int, shard_index: int,
                      num_shards: int, statistics_dir: str, normalization: str, action_window: int,
                      future_action_horizon: int, pinned_shares: Mapping[str, float],
                      shuffle_buffer: int, num_threads: int, image_augmentation: bool,
                      image_size: int = 224) -> tuple[tf.data.Dataset, dict, dict[str, float]]:
    """One host's robot frame stream: (frames, statistics by RLDS name, shares by entry name).

    Frames: `{"image": uint8[S, S, 3], "language_instruction": string, "action": f32[W+H, 7],
    "raw_step": int64, "timestep": int64, "file_path": string, "episode_id": string,
    "dataset_id": int32}`.
    Order: per-dataset frames -> weighted interleave -> shuffle (encoded images) -> decode,
    resize -> augmentation (train, if enabled). Deterministic given `seed`.
    """
    from ecot_jax.data import rlds, transforms
    from ecot_jax.data.oxe.specs import get_dataset_spec

    # Every build is opened before any statistics are computed: a missing one fails in seconds,
    # not after hours of statistics over the datasets before it.
    builders = {}
    for entry in mixture.entries:
        if entry.rlds_name not in builders:
            try:
                builders[entry.rlds_name] = rlds.open_builder(entry.rlds_name, tfds_dir)
            except FileNotFoundError as error:
                raise FileNotFoundError(
                    f"mixture {mixture.name!r} needs dataset {entry.rlds_name!r}: {error}") from None
    statistics = {}
    for name, builder in builders.items():  # sizes first: they set the shares, the shares the threads
        statistics[name] = rlds.dataset_statistics(builder, get_dataset_spec(name),
                                                   statistics_dir=statistics_dir)
    num_transitions = {entry.name: int(statistics[entry.rlds_name]["num_transitions"])
                       for entry in mixture.entries}
    shares = sample_shares(mixture.entries, num_transitions, pinned_shares)
    threads = allocate_threads(num_threads, [shares[name] for name in mixture.names])

    per_dataset = []
    for dataset_id, (entry, dataset_threads) in enumerate(zip(mixture.entries, threads)):
        trajectories, statistics[entry.rlds_name] = rlds.make_trajectory_dataset(
            entry.rlds_name, tfds_dir, train=train, shard_index=shard_index, num_shards=num_shards,
            statistics_dir=statistics_dir, normalization=normalization,
            action_window=action_window, future_action_horizon=future_action_horizon,
            statistics=statistics[entry.rlds_name],
            num_parallel_reads=dataset_threads, shuffle_files=train,
            num_parallel_calls=dataset_threads, seed=seed,
        )
        if train:
            trajectories = trajectories.repeat()
        frames = transforms.flatten_trajectories(trajectories, num_parallel_calls=dataset_threads)
        per_dataset.append(frames.map(_frame_fields(dataset_id), num_parallel_calls=dataset_threads,
                                      deterministic=True))
    frames = interleave_frames(per_dataset, [shares[name] for name in mixture.names],
                               seed=seed, train=train)
    if frames.element_spec["image"].dtype != tf.string:
        # A buffer of 256k decoded 224px frames is ~38 GB; of encoded ones a few GB (openvla #4).
        raise TypeError("robot frames must reach the shuffle buffer with encoded images, got "
                        f"{frames.element_spec['image']}; decode after the shuffle")
    if train and shuffle_buffer > 1:
        frames = frames.shuffle(shuffle_buffer, seed=seed)

    def decode(index, frame):
        image = transforms.decode_image(frame["image"], image_size)
        if image_augmentation:
            image = transforms.augment_image(image, tf.stack([tf.cast(seed, tf.int64), index]))
        return {**frame, "image": image}

    frames = frames.enumerate().map(decode, num_parallel_calls=max(1, num_threads),
                                    deterministic=True)
    return frames, statistics, shares
