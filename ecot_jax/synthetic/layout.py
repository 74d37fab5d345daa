"""Names, versions and sizes of a synthetic world (light: no TensorFlow import).

>>> resolve_size("small", episodes=9)
WorldSize(bridge_episodes=9, fractal_episodes=3, taco_episodes=3, vlm_rows=60)
"""

from __future__ import annotations

import dataclasses

MANIFEST = "manifest.json"
GENERATOR_VERSION = 8         # bump whenever the generated content changes
EPISODES_PER_FILE = 3       # Bridge files hold several episodes: the join needs both keys
DATASET_VERSIONS = {"bridge_orig": "1.0.0", "fractal20220817_data": "0.1.0", "taco_play": "0.1.0",
                    "bridge_noisy": "1.0.0", "bridge_dagger": "1.0.0"}
# Recovery data (Bridge's schema; each `steps/action` is the expert's label for the recorded
# state, not the motion executed there): noise injection, a world option, and DAgger rounds added
# to a world afterwards. Each has its own reasoning JSON beside the world's.
NOISY_DATASET, DAGGER_DATASET = "bridge_noisy", "bridge_dagger"
REASONING_JSONS = {"bridge_orig": "embodied_features_bridge.json",
                   NOISY_DATASET: "embodied_features_bridge_noisy.json",
                   DAGGER_DATASET: "embodied_features_bridge_dagger.json"}
FILE_PREFIXES = {"bridge_orig": "/synthetic/bridge", NOISY_DATASET: "/synthetic/bridge_noisy",
                 DAGGER_DATASET: "/synthetic/bridge_dagger"}


@dataclasses.dataclass(frozen=True)
class WorldSize:
    bridge_episodes: int
    fractal_episodes: int
    taco_episodes: int
    vlm_rows: int

    def __post_init__(self):
        for field in dataclasses.fields(self):
            if getattr(self, field.name) < 1:
                raise ValueError(f"WorldSize.{field.name} must be >= 1; got {getattr(self, field.name)}")


# "small" is the default world (the README main job and the tiny configs train on it). 96 Bridge
# episodes, not 24: a 600-step job on 21 training episodes memorised their instructions and wrote
# broken chains for new ones (docs/results.md, "The main job": parse failures on a separate
# held-out world 0.30 -> 0.01-0.07 over four seeds, with 96 episodes and the main job's 75% ECoT share).
SIZES = {"small": WorldSize(96, 32, 32, 60), "medium": WorldSize(240, 64, 64, 600)}


def resolve_size(size: "str | WorldSize", episodes: int | None = None, *, vlm_rows: int | None = None) -> WorldSize:
    """A named size (optionally with the Bridge episode count overridden, the other two robot
    datasets then getting a third of it, at least 2; and with its vision-language rows
    overridden) or an explicit WorldSize.

    >>> resolve_size("small", 480, vlm_rows=12000)
    WorldSize(bridge_episodes=480, fractal_episodes=160, taco_episodes=160, vlm_rows=12000)
    """
    if isinstance(size, WorldSize):
        chosen = size
    elif size in SIZES:
        chosen = SIZES[size]
    else:
        raise ValueError(f"unknown synthetic world size {size!r}; choose one of {sorted(SIZES)}")
    if episodes is not None:
        others = max(2, episodes // 3)
        chosen = dataclasses.replace(chosen, bridge_episodes=episodes, fractal_episodes=others,
                                     taco_episodes=others)
    if vlm_rows is not None:
        chosen = dataclasses.replace(chosen, vlm_rows=vlm_rows)
    return chosen
