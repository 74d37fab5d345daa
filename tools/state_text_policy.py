"""What the `mini` LLM learns to do when its perception is perfect: an upper bound for the base.

The base reads the scene off 64 image tokens and has not yet acted (docs/results.md, "The
mini-OpenVLA base"). Is that its perception, or the LLM learning to act? This tool takes the image
away and writes the simulator's true state as text where the image tokens go, right after BOS, as
the language stage writes its scenes (`training.language_stage`):

    <s> Scene: the blue ball 312 -48 30; the red block 254 81 0 yaw 12; gripper 300 -20 150 yaw 5 open 100 holding nothing. In: What action should the robot take to put the blue ball in the yellow bowl?
    Out: ▁ <7 action tokens> </s>

(positions in mm in the robot's frame; yaws in degrees, of the blocks only, as the round objects'
do not matter; the opening in percent). Everything else
is the base's: the world's expert and its recovery data (clean episodes and as many at 0.25 x the
step of executed noise, labels always clean), OpenVLA's prompt, q01/q99 normalisation and 256
action bins, the LLM from the language stage's checkpoint, AdamW on the LLM alone. The closed loop
writes the same text from the env's state each step and decodes the 7 action tokens greedily
(only action ids allowed), on `in_distribution` at the train view, rendering off (no image is read).

    python tools/state_text_policy.py --init data/base_world/checkpoints/openvla-mini-KEY-towers-KEY-language-KEY \\
        --tokenizer data/base_world/tokenizer --episodes 480 --steps 3000 --eval_episodes 20 --out runs/state_text

With `--scene tokens` the state is given as the image is, as vectors in the LLM's embedding space
instead of digits: one token per object (colour and kind one-hot, position, yaw) and one for the
gripper (position, yaw, opening, whether it holds something), each mapped by a two-layer MLP (the
projector's shape) trained with the LLM. Text makes the LLM compare numbers written in BPE digits;
tokens give it the continuous positions the image tokens would.

If this policy acts (a success rate), the LLM can learn the task from what a perfect image reading
holds, and the base's gap is perception; if it does not, more perception will not close it.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from ecot_jax.sim.env import TabletopEnv  # noqa: E402
from ecot_jax.training.language_stage import splice_after_bos  # noqa: E402
from ecot_jax.sim.expert import Expert, noise_scale  # noqa: E402
from ecot_jax.sim.splits import TRAIN_OBJECTS  # noqa: E402
from ecot_jax.sim.tasks import make_suite, sample_task  # noqa: E402
from ecot_jax.sim.world import COLOURS, CONTAINER_KINDS, PICKABLE_KINDS  # noqa: E402

RECOVERY_NOISE = 0.25          # x the expert's full step, as the base world's recovery data
MAX_RECORDED_STEPS = 200
SCENES = ("text", "tokens", "tokens_offsets", "tokens_relative")
AXES = {0: "x", 1: "y", 2: "z", 5: "yaw", 6: "gripper"}   # the action dims that move (roll and pitch never do)
SLOTS = TRAIN_OBJECTS[1] + 1   # scene tokens: the most objects a training scene has, then the gripper
KINDS = PICKABLE_KINDS + CONTAINER_KINDS
COLOUR_NAMES = tuple(COLOURS)
WHERE = 2 + len(COLOUR_NAMES) + len(KINDS)     # a scene token's features: present, gripper, colour, kind, then
FEATURES = WHERE + 6 + 2 + 6                   # position (3), yaw (3), opening and holding, offsets (6)


def state_text(state) -> str:
    """The scene as text from the simulator's state (mm, degrees, percent).

    >>> from ecot_jax.sim.dynamics import SimState
    >>> from ecot_jax.sim.world import TableObject
    >>> ball = TableObject("ball", "blue", (0.3124, -0.048, 0.03))
    >>> state_text(SimState.initial([ball], [0.3, -0.02, 0.15, 0.0, 0.0, 0.1]))
    'Scene: the blue ball 312 -48 30; gripper 300 -20 150 yaw 6 open 100 holding nothing.'
    """
    parts = [f"{obj.phrase} {_mm(obj.position)}" + (f" yaw {round(np.degrees(obj.yaw))}" if obj.kind == "block" else "")
             for obj in state.objects]
    held = "nothing" if state.held is None else state.objects[state.held].phrase
    pose = state.pose
    parts.append(f"gripper {_mm(pose[:3])} yaw {round(np.degrees(pose[5]))} open {round(100 * state.opening)} "
                 f"holding {held}")
    return "Scene: " + "; ".join(parts) + "."


def _mm(position) -> str:
    return " ".join(str(round(1000 * float(v))) for v in position[:3])


def state_features(state, task=None, offsets: bool = False) -> np.ndarray:
    """f32[SLOTS, FEATURES]: one row per object (in scene order), empty rows, then the gripper's.
    A row: present, is the gripper, colour one-hot, kind one-hot, position (decimetres), yaw as
    (yaw, sin 4 yaw, cos 4 yaw) (a block looks the same every quarter turn), then the gripper's
    opening and whether it holds something. With `task` (`--scene tokens_relative`, privileged:
    it says which objects the instruction names) the gripper's row ends with the target's and the
    container's offsets from the tool point (decimetres); with `offsets` (`--scene tokens_offsets`,
    not privileged) each object's row ends with its own offset from the tool point, as the vision
    stage puts the gripper's offset in every patch's token; else those columns are 0.

    >>> from ecot_jax.sim.dynamics import SimState
    >>> from ecot_jax.sim.world import TableObject
    >>> rows = state_features(SimState.initial([TableObject("ball", "blue", (0.3, -0.05, 0.0))], [0.3, 0.0, 0.15, 0, 0, 0]))
    >>> rows.shape == (SLOTS, FEATURES), rows[:, 0].tolist(), rows[-1, :2].tolist(), rows[-1, -8:-6].tolist()
    (True, [1.0, 0.0, 0.0, 0.0, 0.0, 1.0], [1.0, 1.0], [1.0, 0.0])
    >>> rows[0, WHERE:WHERE + 3].round(2).tolist()
    [3.0, -0.5, 0.0]
    """
    if len(state.objects) > SLOTS - 1:
        raise ValueError(f"a scene of {len(state.objects)} objects has more than the {SLOTS - 1} scene tokens; "
                         f"state tokens cover training scenes ({TRAIN_OBJECTS[0]}-{TRAIN_OBJECTS[1]} objects)")
    rows = np.zeros((SLOTS, FEATURES), np.float32)

    def place(row, position, yaw):
        rows[row, WHERE:WHERE + 6] = [*(10.0 * np.asarray(position[:3], np.float64)), yaw, np.sin(4 * yaw), np.cos(4 * yaw)]

    for i, obj in enumerate(state.objects):
        rows[i, 0] = 1.0
        rows[i, 2 + COLOUR_NAMES.index(obj.colour)] = 1.0
        rows[i, 2 + len(COLOUR_NAMES) + KINDS.index(obj.kind)] = 1.0
        place(i, obj.position, obj.yaw)
    rows[-1, :2] = 1.0
    place(-1, state.pose[:3], state.pose[5])
    rows[-1, -8:-6] = [state.opening, 0.0 if state.held is None else 1.0]
    if offsets:
        for i, obj in enumerate(state.objects):
            rows[i, -6:-3] = 10.0 * (np.asarray(obj.position) - state.pose[:3])
    if task is not None:
        for column, index in ((-6, task.target_index), (-3, task.container_index)):
            rows[-1, column:column + 3 or None] = 10.0 * (np.asarray(state.objects[index].position) - state.pose[:3])
    return rows


def record(seeds, action_noise: float) -> list[tuple[object, object, np.ndarray, str]]:
    """(simulator state, task, clean expert action f32[7], its phase) per step of the expert's episodes at
    `seeds` (training tasks) but the first ("wait"), executed with `action_noise` x the step of Gaussian noise."""
    env = TabletopEnv(render=False, end_on_success=False, max_steps=MAX_RECORDED_STEPS)
    scale = noise_scale(action_noise)
    rows = []
    for seed in seeds:
        task = sample_task(np.random.default_rng([int(seed), 31]), "training")
        env.reset(int(seed), task)
        expert, noise = Expert(task, int(seed)), np.random.default_rng([int(seed), 8])
        for _ in range(MAX_RECORDED_STEPS):
            action, phase = expert.act(env.state)
            if phase == "done":
                break
            if phase != "wait":
                # The first step's "wait" (a zero action, as Bridge's first frame) is dropped, as the
                # Bridge transform drops it: its state is the start state, which a zero action
                # leaves as it is, so a policy that learned it would wait there for good.
                rows.append((env.state.copy(), task, action.astype(np.float32), phase))
            env.step(action.astype(np.float64) + noise.normal(0.0, 1.0, 7) * scale)
            if env.done:
                break
    return rows


def statistics(actions: np.ndarray) -> dict:
    """OpenVLA's action statistics (q01/q99 bounds on the 6 motion dims; the gripper is not normalised)."""
    return {"q01": np.quantile(actions, 0.01, 0).tolist(), "q99": np.quantile(actions, 0.99, 0).tolist(),
            "min": actions.min(0).tolist(), "max": actions.max(0).tolist(), "mean": actions.mean(0).tolist(),
            "std": actions.std(0).tolist(), "mask": [True] * 6 + [False]}


class SceneRows:
    """Token rows `[BOS] scene prompt ▁ actions EOS`, loss on the action ids and EOS. The scene is
    its text's tokens (`--scene text`) or SLOTS placeholder ids that the state tokens replace."""

    def __init__(self, tokenizer, max_len: int, scene: str = "text"):
        from ecot_jax.text.actions import ActionTokenizer
        from ecot_jax.text.batches import TokenBatcher

        if scene not in SCENES:
            raise ValueError(f"unknown --scene {scene!r}; choose one of {SCENES}")
        self.tokenizer, self.max_len, self.scene = tokenizer, max_len, scene
        self.actions = ActionTokenizer.for_tokenizer(tokenizer)
        self.batcher = TokenBatcher(tokenizer, max_len, "pure", self.actions, action_tag=False)

    def build(self, states, tasks, action_ids) -> dict[str, np.ndarray]:
        """`{"tokens", "token_mask", "loss_mask"}` [N, max_len], and `"features"` f32[N, SLOTS, FEATURES]
        with scene tokens."""
        instructions = [task.instruction for task in tasks]
        batch = self.batcher.robot(list(instructions), [""] * len(instructions), np.asarray(action_ids))
        if batch.dropped.any():
            raise ValueError(f"a prompt does not fit --max_len {self.max_len}: {instructions[int(np.argmax(batch.dropped))]!r}")
        if self.scene == "text":
            scene_ids = self.tokenizer([state_text(s) for s in states], add_special_tokens=False)["input_ids"]
        else:
            scene_ids = [[self.tokenizer.pad_token_id] * SLOTS] * len(states)
        for r, ids in enumerate(scene_ids):
            length = len(ids) + int(batch.token_mask[r].sum())
            if length > self.max_len:      # never cut: the row's action tokens would go first
                raise ValueError(f"a row of {length} tokens exceeds --max_len {self.max_len}: {state_text(states[r])[:80]!r}")
        out = splice_after_bos(batch, scene_ids, self.max_len, self.tokenizer.pad_token_id)
        if self.scene != "text":
            relative, offsets = self.scene == "tokens_relative", self.scene == "tokens_offsets"
            out["features"] = np.stack([state_features(s, t if relative else None, offsets) for s, t in zip(states, tasks)])
        return out


def scene_mlp(key, width: int) -> dict:
    """The state tokens' map into the LLM's width: two layers, as the projector's."""
    import jax

    k1, k2 = jax.random.split(key)
    hidden = 4 * width
    return {"w1": jax.random.normal(k1, (FEATURES, hidden)) * FEATURES ** -0.5, "b1": np.zeros(hidden, np.float32),
            "w2": jax.random.normal(k2, (hidden, width)) * hidden ** -0.5, "b2": np.zeros(width, np.float32)}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--init", required=True, help="a checkpoint whose LLM starts the policy (the language stage's)")
    parser.add_argument("--tokenizer", required=True, help="the world's tokenizer directory")
    parser.add_argument("--scene", default="text", choices=SCENES, help="the state as text or as scene tokens")
    parser.add_argument("--episodes", type=int, default=480, help="clean expert episodes (and as many noisy ones)")
    parser.add_argument("--steps", type=int, default=3000)
    parser.add_argument("--batch", type=int, default=32)
    parser.add_argument("--learning_rate", type=float, default=2e-3)
    parser.add_argument("--max_len", type=int, default=0, help="tokens per row (0: the longest training row's, plus 16 with text)")
    parser.add_argument("--eval_episodes", type=int, default=20)
    parser.add_argument("--eval_max_steps", type=int, default=72, help="steps per closed-loop episode (the closed loop's 72)")
    parser.add_argument("--eval_every", type=int, default=0, help="also run the closed loop every N steps (0: at the end)")
    parser.add_argument("--held_out_episodes", type=int, default=40, help="clean episodes of other seeds, teacher-forced")
    parser.add_argument("--out", required=True, help="where report.json goes")
    args = parser.parse_args(argv)

    import jax
    import jax.numpy as jnp
    import optax

    from ecot_jax.checkpoints import load_checkpoint
    from ecot_jax.data.normalization import normalize_actions, unnormalize_actions
    from ecot_jax.models.vla import VLA
    from ecot_jax.text.tokenizer import load_tokenizer

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    began = time.perf_counter()
    rows = record(range(args.episodes), 0.0) + record(range(10_000, 10_000 + args.episodes), RECOVERY_NOISE)
    states, tasks, actions, _ = zip(*rows)
    actions = np.stack(actions)
    stats = statistics(actions)
    tokenizer = load_tokenizer(args.tokenizer)
    scene_rows = SceneRows(tokenizer, 512, args.scene)
    data = scene_rows.build(states, tasks, scene_rows.actions.encode(normalize_actions(actions, stats)))
    lengths = data["token_mask"].sum(1)
    # a closed-loop state may write a few more digits than any training row
    max_len = args.max_len or int(lengths.max()) + (16 if args.scene == "text" else 0)
    if lengths.max() > max_len:
        raise ValueError(f"a row of {lengths.max()} tokens exceeds --max_len {max_len}")
    scene_rows.max_len = max_len
    data = {k: v[:, :max_len] if k != "features" else v for k, v in data.items()}
    print(f"{len(rows)} rows from {2 * args.episodes} episodes in {time.perf_counter() - began:.0f} s; tokens per "
          f"row median {np.median(lengths):.0f}, max {lengths.max()}; e.g. {state_text(states[0])!r}", flush=True)

    params, meta = load_checkpoint(args.init)
    model = VLA(meta.model.replace(dtype="float32"))

    def logits_of(module, tokens, mask, scene_embeddings):
        positions = jnp.maximum(jnp.cumsum(mask, axis=1, dtype=jnp.int32) - 1, 0)
        embeds = module.llm.embed(tokens)
        if scene_embeddings is not None:
            embeds = embeds.at[:, 1:1 + SLOTS].set(scene_embeddings.astype(embeds.dtype))
        hidden, _ = module.llm.hidden_states(embeds, positions, mask)
        return module.llm.lm_logits(hidden)

    def forward(train, batch):
        scene = None
        if "scene" in train:
            mlp = train["scene"]
            scene = jax.nn.gelu(batch["features"] @ mlp["w1"] + mlp["b1"]) @ mlp["w2"] + mlp["b2"]
        return model.apply({"params": {**params, "llm": train["llm"]}}, batch["tokens"], batch["token_mask"], scene,
                           method=logits_of)

    def loss_fn(train, batch):
        logits = forward(train, batch)[:, :-1]
        targets, weight = batch["tokens"][:, 1:], batch["loss_mask"][:, 1:]
        ce = optax.softmax_cross_entropy_with_integer_labels(logits, targets)
        count = jnp.maximum(weight.sum(), 1)
        return (ce * weight).sum() / count, ((logits.argmax(-1) == targets) * weight).sum() / count

    schedule = optax.warmup_cosine_decay_schedule(0.0, args.learning_rate, min(300, args.steps // 10 + 1), args.steps)
    optimizer = optax.chain(optax.clip_by_global_norm(1.0), optax.adamw(schedule, weight_decay=0.0))
    train = {"llm": params["llm"]}
    if args.scene != "text":
        train["scene"] = scene_mlp(jax.random.PRNGKey(0), meta.model.llm.width)
    opt_state = optimizer.init(train)

    @jax.jit
    def step(train, opt_state, batch):
        (loss, accuracy), grads = jax.value_and_grad(loss_fn, has_aux=True)(train, batch)
        updates, opt_state = optimizer.update(grads, opt_state, train)
        return optax.apply_updates(train, updates), opt_state, loss, accuracy

    first, last = scene_rows.actions.first_id, scene_rows.actions.last_id
    held_rows = record(range(20_000, 20_000 + args.held_out_episodes), 0.0)
    held_states, held_tasks, held_actions, held_phases = zip(*held_rows)
    held_ids = scene_rows.actions.encode(normalize_actions(np.stack(held_actions), stats))
    held = scene_rows.build(held_states, held_tasks, held_ids)
    held_starts = held["loss_mask"].argmax(1)

    @jax.jit
    def answered_ids(train, batch, starts):
        """int[B, 7]: the argmax id at each action position, teacher-forced."""
        logits = forward(train, batch)
        at = starts[:, None] + jnp.arange(7)[None] - 1
        return jnp.take_along_axis(logits, at[..., None], axis=1).argmax(-1)

    def held_out(train) -> dict:
        """Teacher-forced on the held-out clean episodes: the share of frames answered whole (all
        seven ids right) and per axis, per phase of the expert's plan."""
        answers = []
        for start in range(0, len(held_rows), 64):
            chunk = {k: v[start:start + 64] for k, v in held.items()}
            pad = 64 - len(chunk["tokens"])
            chunk = {k: np.concatenate([v, np.repeat(v[:1], pad, 0)]) for k, v in chunk.items()}
            starts = np.concatenate([held_starts[start:start + 64], np.repeat(held_starts[start:start + 1], pad)])
            answers.append(np.asarray(answered_ids(train, chunk, jnp.asarray(starts)))[:64 - pad])
        right = np.concatenate(answers) == held_ids                                  # bool[N, 7]
        phases = np.array(held_phases)
        table = {"frames": len(right), "whole": float(right.all(1).mean()),
                 "axes": {axis: float(right[:, i].mean()) for i, axis in AXES.items()}}
        table["phases"] = {phase: {"frames": int((phases == phase).sum()), "whole": float(right[phases == phase].all(1).mean()),
                                   **{axis: float(right[phases == phase, i].mean()) for i, axis in AXES.items()}}
                           for phase in sorted(set(held_phases))}
        return table

    @jax.jit
    def next_action_id(train, batch, at):
        logits = jnp.take_along_axis(forward(train, batch), at[:, None, None], axis=1)[:, 0]
        ids = jnp.arange(logits.shape[-1])
        return jnp.where((ids >= first) & (ids <= last), logits, -jnp.inf).argmax(-1)

    def closed_loop(train, episodes: int) -> dict:
        """Greedy 7-token answers from the env's state, `episodes` of in_distribution/train in lockstep."""
        suite = make_suite("in_distribution", "train", episodes)
        envs = [TabletopEnv(render=False, max_steps=args.eval_max_steps) for _ in suite]
        for env, (seed, task) in zip(envs, suite):
            env.reset(seed, task)
        while not all(env.done for env in envs):
            live = [env for env in envs if not env.done]
            dummy = np.full((len(live), 7), first, np.int32)
            batch = scene_rows.build([env.state for env in live], [env.task for env in live], dummy)
            starts = batch["loss_mask"].argmax(1)                                   # the first action id
            rows_at = np.arange(len(live))
            for k in range(7):
                chosen = np.asarray(next_action_id(train, batch, jnp.asarray(starts + k - 1)))
                batch["tokens"][rows_at, starts + k] = chosen
            normalised = scene_rows.actions.decode(batch["tokens"][rows_at[:, None], starts[:, None] + np.arange(7)])
            for env, action in zip(live, unnormalize_actions(normalised, stats)):
                env.step(action.astype(np.float64))
        reasons = [env._end_reason() or "timeout" for env in envs]
        return {"episodes": len(envs), "successes": int(sum(env.success() for env in envs)),
                "reasons": {r: reasons.count(r) for r in sorted(set(reasons))},
                "final_distance_cm_median": float(np.median([100 * env.target_distance() for env in envs]))}

    rng = np.random.default_rng(0)
    report = {"args": vars(args), "rows": len(rows), "log": []}
    began = time.perf_counter()
    for index in range(args.steps):
        pick = rng.integers(0, len(rows), args.batch)
        train, opt_state, loss, accuracy = step(train, opt_state, {k: v[pick] for k, v in data.items()})
        done = index + 1
        if done % 100 == 0 or done == args.steps:
            rate = done / (time.perf_counter() - began)
            entry = {"step": done, "loss": float(loss), "action_accuracy": float(accuracy)}
            if done == args.steps or (args.eval_every and done % args.eval_every == 0):
                entry["held_out"] = held_out(train)
                entry["closed_loop"] = closed_loop(train, args.eval_episodes)
            report["log"].append(entry)
            print(f"step {done}/{args.steps}: loss {entry['loss']:.3f}, action token accuracy {entry['action_accuracy']:.3f}; "
                  f"{rate:.2f} steps/s, ETA {(args.steps - done) / rate / 60:.0f} min"
                  + (f"; held out: whole {entry['held_out']['whole']:.3f}, per axis "
                     f"{ {k: round(v, 3) for k, v in entry['held_out']['axes'].items()} }; closed loop {entry['closed_loop']}"
                     if "closed_loop" in entry else ""), flush=True)
            (out / "report.json").write_text(json.dumps(report, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
