"""The tabletop simulator (`ecot_jax.sim`): grasp / release / drop dynamics, end reasons,
the reactive expert in every suite and view, open-loop replay of recorded expert episodes,
determinism, and the expert as a batch policy. Rendering is skipped except where images are
the point, so the whole file stays at a few seconds."""

from __future__ import annotations

import numpy as np
import pytest

from ecot_jax.client.protocols import END_REASONS, BatchPolicy, Env, Observation
from ecot_jax.sim import dynamics
from ecot_jax.sim.dynamics import OFF_TABLE, SimState, advance, container_floor
from ecot_jax.sim.env import TabletopEnv, episode_cameras
from ecot_jax.sim.expert import ExpertBatchPolicy, record_episode
from ecot_jax.sim.tasks import SUITES, Task, make_suite, suite_task
from ecot_jax.sim.world import Scene, TableObject

OPEN, CLOSE = 1.0, 0.0


def _act(dx=0.0, dy=0.0, dz=0.0, gripper=OPEN, dyaw=0.0):
    return np.array([dx, dy, dz, 0.0, 0.0, dyaw, gripper])


def _state(objects, pose):
    return SimState.initial(objects, np.array([*pose, 0.0, 0.0, 0.0]))


BLOCK = TableObject("block", "red", (0.35, 0.0, 0.0))
BOWL = TableObject("bowl", "blue", (0.35, 0.12, 0.0))
PLATE = TableObject("plate", "green", (0.30, -0.12, 0.0))


def _grasped(pose, obj=BLOCK, steps=4):
    state = _state([obj, BOWL, PLATE], pose)
    for _ in range(steps):
        advance(state, _act(gripper=CLOSE))
    return state


# ----------------------------------------------------------------------------- dynamics

def test_grasp_needs_the_fingers_around_the_object_at_its_height():
    held = _grasped((0.35, 0.0, 0.02))
    assert held.held == 0 and held.opening == pytest.approx(dynamics.hold_opening(BLOCK))
    too_high = _grasped((0.35, 0.0, 0.08))
    assert too_high.held is None and too_high.opening == 0.0          # closed on air
    beside = _grasped((0.35, 0.07, 0.02))
    assert beside.held is None and beside.opening == 0.0
    assert beside.objects[0].position == BLOCK.position
    # Half between the fingers: the closing finger pushes it in, and the grasp centres it.
    off_centre = _grasped((0.35, 0.03, 0.02))
    assert off_centre.held == 0 and off_centre.objects[0].position[:2] == pytest.approx((0.35, 0.03))
    container = _grasped((0.35, 0.12, 0.02), obj=BLOCK)
    assert container.held is None                                      # bowls are not pickable


def test_held_object_follows_and_lands_in_the_container_under_it():
    state = _grasped((0.35, 0.0, 0.02))
    for _ in range(3):
        advance(state, _act(dz=0.04, gripper=CLOSE))
    for _ in range(3):
        advance(state, _act(dy=0.04, gripper=CLOSE))
    block = state.objects[0]
    assert block.position == pytest.approx((0.35, 0.12, 0.12)) and state.support[0] is None
    events = advance(state, _act(gripper=OPEN))
    assert state.held is None and state.support[0] == 1                # in the bowl
    assert state.objects[0].position[2] == pytest.approx(container_floor(BOWL))
    assert events == ["released the red block in the blue bowl"]


def test_release_elsewhere_falls_to_the_table_and_off_the_edge_is_off_the_table():
    state = _grasped((0.35, 0.0, 0.02))
    advance(state, _act(dz=0.05, gripper=CLOSE))
    advance(state, _act(gripper=OPEN))
    assert state.support[0] is None and state.objects[0].position[2] == 0.0
    assert state.fallen == [(0, pytest.approx(0.05))]
    state = _grasped((0.35, 0.0, 0.02))
    for _ in range(10):
        advance(state, _act(dy=0.05, gripper=CLOSE))
    assert state.pose[1] == pytest.approx(dynamics.WORKSPACE_LIMITS[1, 1])  # workspace limit
    advance(state, _act(gripper=OPEN))
    assert state.support[0] == OFF_TABLE


def test_workspace_and_per_step_limits_clip_the_motion():
    state = _state([BLOCK], (0.35, 0.0, 0.05))
    advance(state, _act(dx=1.0, dz=-1.0, dyaw=2.0))
    assert state.pose[0] == pytest.approx(0.35 + dynamics.MAX_STEP)
    assert state.pose[2] == pytest.approx(dynamics.WORKSPACE_LIMITS[2, 0])
    assert state.pose[5] == pytest.approx(dynamics.MAX_TURN)


def _env_with(objects, target, container, pose):
    env = TabletopEnv(render=False, max_steps=20)
    task = Task(Scene(tuple(objects)), target, container, "put the red block in the blue bowl", "test")
    env.reset(0, task)
    env.state.pose[:] = [*pose, 0.0, 0.0, 0.0]
    return env


def _run(env, actions):
    for action in actions:
        obs, reward, done, info = env.step(action)
        if done:
            return reward, info
    return reward, info


@pytest.mark.parametrize("plan, reason", [
    # close, lift, carry over the bowl, open: success
    ([_act(gripper=CLOSE)] * 2 + [_act(dz=0.04, gripper=CLOSE)] * 2
     + [_act(dy=0.04, gripper=CLOSE)] * 3 + [_act()], "success"),
    # close, lift 8 cm, open over the table: dropped
    ([_act(gripper=CLOSE)] * 2 + [_act(dz=0.04, gripper=CLOSE)] * 2 + [_act()], "dropped"),
    # close, lift, carry over the plate (the wrong container), open
    ([_act(gripper=CLOSE)] * 2 + [_act(dz=0.04, gripper=CLOSE)] * 2
     + [_act(dx=-0.025, dy=-0.04, gripper=CLOSE)] * 2 + [_act(dy=-0.04, gripper=CLOSE)] + [_act()],
     "wrong_container"),
    # carry it off the table's side and let go
    ([_act(gripper=CLOSE)] * 2 + [_act(dz=0.04, gripper=CLOSE)] * 2
     + [_act(dy=0.05, gripper=CLOSE)] * 9 + [_act()], "off_table"),
    ([_act()] * 20, "timeout"),
    ([np.array([0.0, 0.0, np.inf, 0.0, 0.0, 0.0, 1.0])], "invalid_action"),
    ([np.zeros(6)], "invalid_action"),
])
def test_episodes_end_with_the_reason_that_happened(plan, reason):
    env = _env_with([BLOCK, BOWL, PLATE], 0, 1, (0.35, 0.0, 0.02))
    reward, info = _run(env, plan)
    assert info["reason"] == reason and reason in END_REASONS
    assert info["success"] == (reason == "success") and reward == float(reason == "success")
    with pytest.raises(RuntimeError, match="call reset"):
        env.step(_act())


def test_putting_another_object_away_ends_the_episode():
    other = TableObject("ball", "yellow", (0.35, 0.0, 0.0))
    env = _env_with([BLOCK.moved_to((0.45, -0.05, 0.0)), BOWL, PLATE, other], 0, 1, (0.35, 0.0, 0.022))
    plan = [_act(gripper=CLOSE)] * 2 + [_act(dz=0.04, gripper=CLOSE)] + [_act(dy=0.04, gripper=CLOSE)] * 3 + [_act()]
    assert _run(env, plan)[1]["reason"] == "wrong_object"


def test_fingers_can_knock_an_object_off_the_table():
    edge = TableObject("ball", "red", (0.35, 0.385, 0.0))
    env = _env_with([edge, BOWL, PLATE], 0, 1, (0.35, 0.33, 0.02))
    reward, info = _run(env, [_act(gripper=CLOSE)] * 4 + [_act(dy=0.03, gripper=CLOSE)] * 4)
    assert info["reason"] == "off_table" and any("off the table" in e for e in info["events"])


# ------------------------------------------------------------------------------ the expert

@pytest.mark.parametrize("suite", SUITES)
def test_expert_succeeds_in_every_suite(suite):
    env = TabletopEnv(render=False)
    for seed, task in make_suite(suite, episodes=200):
        episode = record_episode(env, seed, task)
        assert episode.success and episode.phases[-1] == "done", (suite, seed, task.instruction)


def test_expert_succeeds_through_the_policy_action_path():
    """What a policy that answers the expert's tokens exactly would do: each expert action is
    normalised with the shipped base's Bridge statistics, binned into its 256 action tokens,
    decoded to bin centres and un-normalised, as `ECoTPolicy` does, then executed. Nothing the
    expert needs is lost on that path (the quantised steps sit on bin centres up to 1/255)."""
    import json
    import pathlib

    from ecot_jax.data.normalization import normalize_actions, unnormalize_actions
    from ecot_jax.sim.expert import expert_action
    from ecot_jax.text.actions import ActionTokenizer

    config = pathlib.Path(__file__).resolve().parents[1] / "data" / "base_mini" / "config.json"
    stats = json.loads(config.read_text())["norm_stats"]["bridge_orig"]
    tokens = ActionTokenizer(base_vocab_size=1024)
    env = TabletopEnv(render=False)
    for suite in ("in_distribution", "spatial"):
        for seed, task in make_suite(suite, episodes=20):
            env.reset(seed, task)
            done = False
            while not done:
                ids = tokens.encode(normalize_actions(expert_action(env)[None], stats))
                _, _, done, info = env.step(unnormalize_actions(tokens.decode(ids), stats)[0])
            assert info["reason"] == "success", (suite, seed, info["reason"])


def test_expert_succeeds_under_action_noise(load_tool):
    """The 0.25 x step point of the noise curve (docs/results.md, `tools/expert_noise_curve.py`):
    the env executes the expert's action plus Gaussian noise and the expert re-plans each step."""
    curve = load_tool("expert_noise_curve")
    env = TabletopEnv(render=False)
    for suite in SUITES:
        outcomes = [curve.run_episode(env, seed, task, 0.25)[0] for seed, task in make_suite(suite, episodes=40)]
        assert np.mean(outcomes) >= 0.95, (suite, np.mean(outcomes))


def test_expert_plans_from_the_state_alone():
    """No history: two experts of an episode plan the same from any state, acting changes
    neither, and a copy of a state mid-episode gets the plan of the original."""
    from ecot_jax.sim.expert import Expert

    seed, task = make_suite("clutter", episodes=1, first_seed=3)[0]
    env = TabletopEnv(render=False)
    env.reset(seed, task)
    rng = np.random.default_rng(0)
    first, second = Expert(task, seed), Expert(task, seed)
    while not env.done:
        action, phase = first.act(env.state)
        again, phase_again = second.act(env.state.copy())
        np.testing.assert_array_equal(action, again)
        assert phase == phase_again
        env.step(action + rng.normal(0.0, 0.004, 7) * [1, 1, 1, 0, 0, 0, 0])
    assert env.success()


def test_expert_at_zero_noise_follows_the_exact_reaching_expert_where_nothing_was_drawn():
    """Against episodes of the expert before its waypoints had a tolerance (reached exactly, with
    heights and an arc side drawn per seed; stored in tests/data): the same phases in the same
    order, and the phases whose waypoint is where an object is (not a drawn height or arc) end
    within the tolerance of where they ended then, across the table."""
    import json
    from pathlib import Path

    from ecot_jax.sim.expert import REACH_METRES

    stored = json.loads((Path(__file__).parent / "data" / "expert_v5_episodes.json").read_text())["episodes"]
    env = TabletopEnv(render=False)
    for old in stored:
        episode = record_episode(env, old["seed"], suite_task(old["suite"], old["seed"]))
        assert episode.success
        runs, t = [], 0
        for phase in episode.phases:
            if runs and runs[-1][0] == phase:
                runs[-1][1] += 1
            else:
                runs.append([phase, 1])
        assert [p for p, _ in runs] == [p for p, _, _ in old["phases"]], old["suite"]
        for (phase, count), (_, _, old_pose) in zip(runs, old["phases"]):
            t += count
            pose = episode.poses[min(t, episode.num_steps - 1), :6]
            if phase in ("approach", "descend", "grasp", "lower"):
                assert np.abs(pose[:2] - old_pose[:2]).max() <= 2 * REACH_METRES + 1e-9, (old["suite"], phase)


def test_noisy_recordings_carry_the_clean_labels_of_the_visited_states():
    """DART-style recording: the env executes action + noise, the recorded action is the expert's
    clean action at the recorded state, and the episode is a function of (seed, task, noise)."""
    from ecot_jax.sim.expert import Expert, noise_scale

    seed, task = make_suite("in_distribution", episodes=1, first_seed=5)[0]
    env = TabletopEnv(render=False)
    episode = record_episode(env, seed, task, action_noise=0.25)
    again = record_episode(env, seed, task, action_noise=0.25)
    np.testing.assert_array_equal(episode.poses, again.poses)
    assert episode.success and episode.end_reason == "done" and episode.action_noise == 0.25
    executed = episode.poses[1:, :6] - episode.poses[:-1, :6]
    assert np.abs(executed - episode.actions[:-1, :6]).max() > 0.01      # the noise was executed
    expert = Expert(task, seed)
    env.reset(seed, task)
    env.end_on_success = False
    for t in range(episode.num_steps):       # replay what was executed; label = the clean action there
        action, phase = expert.act(env.state)
        np.testing.assert_allclose(action, episode.actions[t], atol=1e-6, err_msg=f"step {t}")
        assert phase == episode.phases[t]
        if t < episode.num_steps - 1:
            env.step(np.r_[executed[t], action[6]])
    assert noise_scale(0.5)[:3].tolist() == [0.015] * 3 and noise_scale(0.5)[6] == 0.0
    with pytest.raises(ValueError, match="action_noise"):
        record_episode(env, seed, task, action_noise=-1.0)


@pytest.mark.parametrize("view", ["train", "ood"])
def test_expert_batch_policy_drives_envs_in_lockstep(view):
    """Rendered envs in both views, one `act` call per step for all of them."""
    suites = [("spatial", 0), ("clutter", 1), ("unseen_objects", 2)]
    envs = [TabletopEnv(view=view) for _ in suites]
    policy = ExpertBatchPolicy(envs)
    assert isinstance(policy, BatchPolicy) and isinstance(envs[0], Env)
    observations = [env.reset(seed, suite_task(name, seed)) for env, (name, seed) in zip(envs, suites)]
    policy.reset(range(len(envs)))
    live, reasons = list(range(len(envs))), {}
    while live:
        acts = policy.act(live, [observations[i] for i in live])
        for slot, act in zip(list(live), acts):
            observations[slot], _, done, info = envs[slot].step(act.action)
            assert observations[slot].image_0.shape == (256, 256, 3)
            if done:
                reasons[slot] = info["reason"]
                live.remove(slot)
    assert reasons == {0: "success", 1: "success", 2: "success"}


def test_recorded_episodes_replay_open_loop_to_their_states():
    env = TabletopEnv(render=False)
    for suite in ("in_distribution", "clutter", "spatial"):
        seed, task = make_suite(suite, episodes=1, first_seed=7)[0]
        episode = record_episode(env, seed, task)
        env.end_on_success = False
        env.reset(seed, task)
        for t in range(episode.num_steps):
            np.testing.assert_array_equal(env.state.proprio, episode.states[t])
            np.testing.assert_array_equal([o.position for o in env.state.objects],
                                          episode.object_positions[t])
            if t < episode.num_steps - 1:
                env.step(episode.actions[t])
        assert env.success()


def test_env_observation_is_the_recorded_bridge_frame():
    """The data writer's frames (before JPEG) are the env's observations, step for step."""
    from ecot_jax.synthetic.generate import _bridge_examples

    env = TabletopEnv(render=False)
    seed, task = make_suite("in_distribution", episodes=1, first_seed=4)[0]
    episode = record_episode(env, seed, task)
    example = next(_bridge_examples(0, [episode], 0, {}, [], lambda: None))
    rendered = TabletopEnv(end_on_success=False)
    obs = rendered.reset(seed, task)
    for t, step in enumerate(example["steps"]):
        np.testing.assert_array_equal(obs.image_0, step["observation"]["image_0"])
        np.testing.assert_array_equal(obs.image_1, step["observation"]["image_1"])
        np.testing.assert_array_equal(obs.proprio, step["observation"]["state"])
        assert obs.instruction == step["language_instruction"]
        if t < episode.num_steps - 1:
            obs = rendered.step(episode.actions[t])[0]


def test_env_is_deterministic_per_seed():
    task = suite_task("clutter", 5)
    first, second, other = TabletopEnv(), TabletopEnv(), TabletopEnv()
    a, b = first.reset(5, task), second.reset(5, task)
    np.testing.assert_array_equal(a.image_0, b.image_0)
    assert not np.array_equal(a.image_0, other.reset(6, task).image_0)   # another camera jitter
    action = _act(dx=0.02, dz=-0.01, gripper=CLOSE)
    np.testing.assert_array_equal(first.step(action)[0].image_0, second.step(action)[0].image_0)
    ood = TabletopEnv(view="ood").reset(5, task)
    assert not np.array_equal(ood.image_0, a.image_0)
    assert np.abs(episode_cameras(5, "ood")[0].position - episode_cameras(5)[0].position).max() > 0.2
    assert isinstance(a, Observation) and a.instruction == task.instruction
    with pytest.raises(ValueError, match="unknown camera view"):
        TabletopEnv(view="top")
    with pytest.raises(TypeError, match="Task"):
        first.reset(0, "put the red block in the bowl")


@pytest.mark.parametrize("perturbation", ["drop_while_carrying", "target_moved_before_grasp"])
def test_expert_replans_from_the_current_state(perturbation):
    """Not an open-loop replay: the expert recovers when the world stops matching its plan."""
    from ecot_jax.sim.expert import Expert

    for seed, task in make_suite("clutter", episodes=20):
        env = TabletopEnv(render=False, end_on_success=False)
        env.reset(seed, task)
        expert, state, perturbed = Expert(task, seed), env.state, False
        for _ in range(150):
            action, phase = expert.act(state)
            if phase == "done":
                break
            if not perturbed and perturbation == "drop_while_carrying" and phase == "carry":
                action = _act(gripper=OPEN)              # the object slips out
                perturbed = True
            elif not perturbed and perturbation == "target_moved_before_grasp" and phase == "descend":
                target = state.objects[task.target_index]
                x, y, _ = target.position                 # someone slides it 3 cm aside
                state.objects[task.target_index] = target.moved_to((x - 0.03, y, 0.0))
                perturbed = True
            advance(state, action)
        assert perturbed and phase == "done" and env.success(), (seed, task.instruction)


def test_closed_loop_records_grasps_and_the_closest_approach():
    """Episodes that fail still say how far they got: the expert holds its target and reaches
    it; a policy that never moves neither grasps nor comes closer than where it started."""
    from ecot_jax.client.protocols import PolicyAct
    from ecot_jax.eval.closed_loop.runner import run_closed_loop
    from ecot_jax.sim.adapters.worlds import EpisodeSpec

    specs = [EpisodeSpec("in_distribution", "train", seed, suite_task("in_distribution", seed)) for seed in (0, 1)]
    make_env = lambda view: TabletopEnv(view=view, render=False, max_steps=12)  # noqa: E731

    class Still:
        def reset(self, slots):
            pass

        def act(self, slots, observations):
            return [PolicyAct(action=np.array([0, 0, 0, 0, 0, 0, 1.0], np.float32), chain_text="", action_valid=True)
                    for _ in slots]

    still = run_closed_loop(specs, make_env, lambda envs: Still(), batch=2, gif_episodes=0, progress=False)
    expert = run_closed_loop(specs, lambda view: TabletopEnv(view=view, render=False), ExpertBatchPolicy, batch=2,
                             gif_episodes=0, progress=False)
    for seed, record in zip((0, 1), still.records):
        env = make_env("train")
        env.reset(seed, suite_task("in_distribution", seed))
        assert not record.grasped_target and record.min_target_distance == pytest.approx(env.target_distance())
    assert all(r.success and r.grasped_target and r.min_target_distance < 0.01 for r in expert.records)
    summary = expert.summaries["in_distribution"]["train"]
    assert summary["grasp_rate"] == 1.0 and summary["median_min_target_distance_m"] < 0.01
    assert still.summaries["in_distribution"]["train"]["grasp_rate"] == 0.0


def test_no_label_depends_on_a_choice_the_image_does_not_show(load_tool):
    """tools/label_ambiguity.py: no other seed's expert acts differently from any visited state and
    no motion is off the quantum grid; an expert that draws its hover height per seed is caught."""
    from ecot_jax.sim.expert import Expert

    tool = load_tool("label_ambiguity")
    report = tool.measure(episodes=3, other_seeds=2)
    assert report["frames"] > 60 and report["hidden"] == 0.0 and report["sub_quantum"] == 0.0

    class DrawnHover(Expert):
        def __init__(self, task, seed):
            super().__init__(task, seed)
            self.hover = float(np.random.default_rng(seed).uniform(0.06, 0.08))

    tool.Expert = DrawnHover
    drawn = tool.measure(episodes=3, other_seeds=2)
    assert drawn["hidden"] > 0.03 and drawn["per_phase"]["approach"]["hidden"] > 0.1
