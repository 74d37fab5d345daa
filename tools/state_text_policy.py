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

If this policy acts (a success rate, a steering margin), the LLM can learn the task from what
the image holds, and the base's gap is perception; if it does not, more perception will not help.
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
from ecot_jax.sim.expert import Expert, noise_scale  # noqa: E402
from ecot_jax.sim.tasks import make_suite, sample_task  # noqa: E402

RECOVERY_NOISE = 0.25          # x the expert's full step, as the base world's recovery data
MAX_RECORDED_STEPS = 200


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


def record(seeds, action_noise: float) -> list[tuple[str, str, np.ndarray]]:
    """(scene text, instruction, clean expert action f32[7]) per step of the expert's episodes at
    `seeds` (training tasks), executed with `action_noise` x the step of Gaussian noise."""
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
            rows.append((state_text(env.state), task.instruction, action.astype(np.float32)))
            env.step(action.astype(np.float64) + noise.normal(0.0, 1.0, 7) * scale)
            if env.done:
                break
    return rows


def statistics(actions: np.ndarray) -> dict:
    """OpenVLA's action statistics (q01/q99 bounds on the 6 motion dims; the gripper is not normalised)."""
    return {"q01": np.quantile(actions, 0.01, 0).tolist(), "q99": np.quantile(actions, 0.99, 0).tolist(),
            "min": actions.min(0).tolist(), "max": actions.max(0).tolist(), "mean": actions.mean(0).tolist(),
            "std": actions.std(0).tolist(), "mask": [True] * 6 + [False]}


class TextRows:
    """Token rows `[BOS] scene prompt ▁ actions EOS`, loss on the action ids and EOS."""

    def __init__(self, tokenizer, max_len: int):
        from ecot_jax.text.actions import ActionTokenizer
        from ecot_jax.text.batches import TokenBatcher

        self.tokenizer, self.max_len = tokenizer, max_len
        self.actions = ActionTokenizer.for_tokenizer(tokenizer)
        self.batcher = TokenBatcher(tokenizer, max_len, "pure", self.actions, action_tag=False)

    def build(self, scenes, instructions, action_ids) -> dict[str, np.ndarray]:
        batch = self.batcher.robot(list(instructions), [""] * len(instructions), np.asarray(action_ids))
        if batch.dropped.any():
            raise ValueError(f"a prompt does not fit --max_len {self.max_len}: {instructions[int(np.argmax(batch.dropped))]!r}")
        scene_ids = self.tokenizer(list(scenes), add_special_tokens=False)["input_ids"]
        out = {"tokens": np.full((len(scenes), self.max_len), self.tokenizer.pad_token_id, np.int32),
               "token_mask": np.zeros((len(scenes), self.max_len), bool),
               "loss_mask": np.zeros((len(scenes), self.max_len), bool)}
        for r, ids in enumerate(scene_ids):
            n = int(batch.token_mask[r].sum())
            row = np.concatenate([batch.tokens[r, :1], ids, batch.tokens[r, 1:n]])
            if len(row) > self.max_len:
                raise ValueError(f"a row of {len(row)} tokens exceeds --max_len {self.max_len}: {scenes[r][:80]!r}")
            targets = np.concatenate([[False], np.zeros(len(ids), bool), batch.loss_mask[r, 1:n]])
            out["tokens"][r, :len(row)], out["token_mask"][r, :len(row)], out["loss_mask"][r, :len(row)] = row, True, targets
        return out


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--init", required=True, help="a checkpoint whose LLM starts the policy (the language stage's)")
    parser.add_argument("--tokenizer", required=True, help="the world's tokenizer directory")
    parser.add_argument("--episodes", type=int, default=480, help="clean expert episodes (and as many noisy ones)")
    parser.add_argument("--steps", type=int, default=3000)
    parser.add_argument("--batch", type=int, default=32)
    parser.add_argument("--learning_rate", type=float, default=2e-3)
    parser.add_argument("--max_len", type=int, default=224)
    parser.add_argument("--eval_episodes", type=int, default=20)
    parser.add_argument("--eval_max_steps", type=int, default=72, help="steps per closed-loop episode (the closed loop's 72)")
    parser.add_argument("--eval_every", type=int, default=0, help="also run the closed loop every N steps (0: at the end)")
    parser.add_argument("--out", required=True, help="where the report (and the trained LLM) go")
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
    scenes, instructions, actions = zip(*rows)
    actions = np.stack(actions)
    stats = statistics(actions)
    tokenizer = load_tokenizer(args.tokenizer)
    text_rows = TextRows(tokenizer, args.max_len)
    data = text_rows.build(scenes, instructions, text_rows.actions.encode(normalize_actions(actions, stats)))
    lengths = data["token_mask"].sum(1)
    print(f"{len(rows)} rows from {2 * args.episodes} episodes in {time.perf_counter() - began:.0f} s; tokens per "
          f"row median {np.median(lengths):.0f}, max {lengths.max()}; e.g. {scenes[0]!r}", flush=True)

    params, meta = load_checkpoint(args.init)
    model = VLA(meta.model.replace(dtype="float32"))

    def text_logits(module, tokens, mask):
        positions = jnp.maximum(jnp.cumsum(mask, axis=1, dtype=jnp.int32) - 1, 0)
        hidden, _ = module.llm.hidden_states(module.llm.embed(tokens), positions, mask)
        return module.llm.lm_logits(hidden)

    def loss_fn(llm, batch):
        logits = model.apply({"params": {**params, "llm": llm}}, batch["tokens"], batch["token_mask"],
                             method=text_logits)[:, :-1]
        targets, weight = batch["tokens"][:, 1:], batch["loss_mask"][:, 1:]
        ce = optax.softmax_cross_entropy_with_integer_labels(logits, targets)
        count = jnp.maximum(weight.sum(), 1)
        return (ce * weight).sum() / count, ((logits.argmax(-1) == targets) * weight).sum() / count

    schedule = optax.warmup_cosine_decay_schedule(0.0, args.learning_rate, min(300, args.steps // 10 + 1), args.steps)
    optimizer = optax.chain(optax.clip_by_global_norm(1.0), optax.adamw(schedule, weight_decay=0.0))
    llm = params["llm"]
    opt_state = optimizer.init(llm)

    @jax.jit
    def step(llm, opt_state, batch):
        (loss, accuracy), grads = jax.value_and_grad(loss_fn, has_aux=True)(llm, batch)
        updates, opt_state = optimizer.update(grads, opt_state, llm)
        return optax.apply_updates(llm, updates), opt_state, loss, accuracy

    first, last = text_rows.actions.first_id, text_rows.actions.last_id

    @jax.jit
    def next_action_id(llm, tokens, mask, at):
        logits = model.apply({"params": {**params, "llm": llm}}, tokens, mask, method=text_logits)
        logits = jnp.take_along_axis(logits, at[:, None, None], axis=1)[:, 0]
        ids = jnp.arange(logits.shape[-1])
        return jnp.where((ids >= first) & (ids <= last), logits, -jnp.inf).argmax(-1)

    def closed_loop(llm, episodes: int) -> dict:
        """Greedy 7-token answers from the env's state text, `episodes` of in_distribution/train in lockstep."""
        suite = make_suite("in_distribution", "train", episodes)
        envs = [TabletopEnv(render=False, max_steps=args.eval_max_steps) for _ in suite]
        for env, (seed, task) in zip(envs, suite):
            env.reset(seed, task)
        dummy = np.zeros((1, 7), np.int32) + first
        while not all(env.done for env in envs):
            live = [env for env in envs if not env.done]
            built = [text_rows.build([state_text(env.state)], [env.task.instruction], dummy) for env in live]
            tokens = np.concatenate([b["tokens"] for b in built])
            mask = np.concatenate([b["token_mask"] for b in built])
            starts = np.array([int(np.argmax(b["loss_mask"][0])) for b in built])   # the first action id
            for k in range(7):
                at = starts + k - 1
                chosen = np.asarray(next_action_id(llm, tokens, mask, jnp.asarray(at)))
                tokens[np.arange(len(live)), starts + k] = chosen
            normalised = text_rows.actions.decode(tokens[np.arange(len(live))[:, None], starts[:, None] + np.arange(7)])
            for env, action in zip(live, unnormalize_actions(normalised, stats)):
                env.step(action.astype(np.float64))
        reasons = [env._end_reason() or "timeout" for env in envs]
        successes = sum(env.success() for env in envs)
        return {"episodes": len(envs), "successes": int(successes),
                "reasons": {r: reasons.count(r) for r in sorted(set(reasons))},
                "final_distance_cm_median": float(np.median([100 * env.target_distance() for env in envs]))}

    rng = np.random.default_rng(0)
    report = {"args": vars(args), "rows": len(rows), "log": []}
    began = time.perf_counter()
    for index in range(args.steps):
        pick = rng.integers(0, len(rows), args.batch)
        llm, opt_state, loss, accuracy = step(llm, opt_state, {k: v[pick] for k, v in data.items()})
        done = index + 1
        if done % 100 == 0 or done == args.steps:
            rate = done / (time.perf_counter() - began)
            entry = {"step": done, "loss": float(loss), "action_accuracy": float(accuracy)}
            if done == args.steps or (args.eval_every and done % args.eval_every == 0):
                entry["closed_loop"] = closed_loop(llm, args.eval_episodes)
            report["log"].append(entry)
            print(f"step {done}/{args.steps}: loss {entry['loss']:.3f}, action token accuracy {entry['action_accuracy']:.3f}; "
                  f"{rate:.2f} steps/s, ETA {(args.steps - done) / rate / 60:.0f} min"
                  + (f"; closed loop {entry['closed_loop']}" if "closed_loop" in entry else ""), flush=True)
            (out / "report.json").write_text(json.dumps(report, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
