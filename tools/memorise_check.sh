#!/usr/bin/env bash
# Can the `mini` VLA memorise a handful of training episodes, and does a policy that has memorised
# them act them out? Trains the no-reasoning baseline (configs/openvla_bridge.py:tiny at the `mini`
# size, from the generated random init) on a world of EPISODES Bridge episodes, then runs
# tools/replay_check.py on every training episode of that world: the closed loop from each recorded
# start, and the policy's action against the label on every recorded frame (on_path.json).
#
#   bash tools/memorise_check.sh 3 2000 8        # 3 episodes (2 train, 1 held out), 2000 steps of 8
#
# Arguments: EPISODES (Bridge episodes of the world data/memorise_world_EPISODES), STEPS, BATCH and
# optionally the run directory (default runs/memorise_EPISODES_STEPS; a rerun resumes it). Logs go
# to RUN/train.log and RUN/replay_check.log; the result is RUN/replay_check/{closed_loop,on_path,on_path_stored_frames}.json.
set -euo pipefail
cd "$(dirname "$0")/.."
episodes=${1:?Bridge episodes of the world, e.g. 3}
steps=${2:-2000}
batch=${3:-8}
world=data/memorise_world_$episodes
run=${4:-runs/memorise_${episodes}_${steps}}
mkdir -p "$run"
python train.py --config=configs/openvla_bridge.py:tiny --workdir="$run" --config.model.size=mini \
  --config.data.root="$world" --config.data.synthetic_episodes="$episodes" --config.tokenizer="$world/tokenizer" \
  --config.data.reasoning_json="$world/embodied_features_bridge.json" --config.num_steps="$steps" --config.data.global_batch_size="$batch" \
  --config.checkpoint.every=500 > "$run/train.log" 2>&1
train=$(python -c "import sys; from ecot_jax.synthetic import read_manifest; \
print(read_manifest(sys.argv[1])['datasets']['bridge_orig']['splits']['train'])" "$world")
python tools/replay_check.py --checkpoint="$run" --data_root="$world" --episodes="$train" --batch="$train" \
  --out="$run/replay_check" --stored_frames > "$run/replay_check.log" 2>&1
tail -n 3 "$run/replay_check.log"
