"""TensorFlow conversions shared by the per-dataset standardisations: gripper encodings,
state-difference action relabelling and quaternion -> Euler angles.

Everything here works on whole trajectories (leading axis = time) inside `tf.data` maps.
Conventions after conversion: gripper 1.0 = open, 0.0 = closed.

    >>> binarize_gripper_actions(tf.constant([1.0, 0.5, 0.02, 0.3, 0.99])).numpy()
    array([1., 0., 0., 1., 1.], dtype=float32)
"""

from __future__ import annotations

import tensorflow as tf

OPEN_THRESHOLD = 0.95  # gripper command above this counts as "open"
CLOSED_THRESHOLD = 0.05  # below this counts as "closed"
RELATIVE_GRIPPER_DEADBAND = 0.1  # |relative command| below this means "no change"


def binarize_gripper_actions(gripper: tf.Tensor) -> tf.Tensor:
    """Continuous gripper commands f32[T] in [0, 1] -> {0, 1}.

    Values > 0.95 become 1, values < 0.05 become 0. A run of in-between values takes the
    value of the first decided command *after* it (the state the gripper is moving to);
    a run at the very end keeps the raw last value (nothing decided follows it).
    """
    gripper = tf.cast(gripper, tf.float32)
    is_open = gripper > OPEN_THRESHOLD
    is_closed = gripper < CLOSED_THRESHOLD
    undecided = tf.logical_not(tf.logical_or(is_open, is_closed))
    open_value = tf.cast(is_open, tf.float32)

    def step_backwards(following_value, t):
        return tf.where(undecided[t], following_value, open_value[t])

    return tf.scan(step_backwards, tf.range(tf.shape(gripper)[0]), initializer=gripper[-1], reverse=True)


def invert_gripper_actions(gripper: tf.Tensor) -> tf.Tensor:
    """Absolute gripper with 1 = closed -> 1 = open."""
    return 1.0 - gripper


def relative_to_absolute_gripper(relative: tf.Tensor) -> tf.Tensor:
    """Relative gripper commands f32[T] (+1 close, -1 open, ~0 no change) -> absolute f32[T].

    Each step holds the last non-zero command. Before the first command the gripper is
    assumed to be in the opposite state of that command (a first "close" means it was
    open); with no command at all it is open the whole episode.

        >>> relative_to_absolute_gripper(tf.constant([0.0, 1.0, 0.0, -1.0])).numpy()
        array([1., 0., 0., 1.], dtype=float32)
    """
    # +1 = open, -1 = closed, 0 = keep
    direction = tf.where(
        relative < -RELATIVE_GRIPPER_DEADBAND,
        1,
        tf.where(relative > RELATIVE_GRIPPER_DEADBAND, -1, 0),
    )
    first_command = direction[tf.argmax(tf.cast(direction != 0, tf.int32), axis=0)]
    initial = tf.where(first_command == 0, 1, -first_command)

    def hold(previous, t):
        return tf.where(direction[t] == 0, previous, direction[t])

    held = tf.scan(hold, tf.range(tf.shape(relative)[0]), initializer=initial)
    return tf.cast(held, tf.float32) / 2.0 + 0.5


def slice_steps(trajectory: dict, start: int | None = None, stop: int | None = None) -> dict:
    """Applies `x[start:stop]` to every per-step tensor of a (nested) trajectory dict."""
    return tf.nest.map_structure(lambda x: x[start:stop], trajectory)


def relabel_actions_from_states(trajectory: dict) -> dict:
    """Bridge relabelling: movement action t = state[t+1, :6] - state[t, :6]; the gripper dim
    keeps the commanded value; the last step (no next state) is dropped."""
    state = trajectory["observation"]["state"]
    movement = state[1:, :6] - state[:-1, :6]
    gripper = trajectory["action"][:-1, -1:]
    trajectory = slice_steps(trajectory, stop=-1)
    trajectory["action"] = tf.concat([movement, gripper], axis=1)
    return trajectory


def euler_from_quaternion(quaternion: tf.Tensor) -> tf.Tensor:
    """Quaternions f32[..., 4] as (x, y, z, w) -> (roll, pitch, yaw) f32[..., 3] with
    R = Rz(yaw) Ry(pitch) Rx(roll), the convention of tensorflow_graphics'
    `euler.from_quaternion` (scipy: `Rotation.from_quat(q).as_euler("xyz")`).
    """
    x, y, z, w = tf.unstack(tf.cast(quaternion, tf.float32), axis=-1)
    r00 = 1.0 - 2.0 * (y * y + z * z)
    r10 = 2.0 * (x * y + w * z)
    r20 = 2.0 * (x * z - w * y)
    r21 = 2.0 * (y * z + w * x)
    r22 = 1.0 - 2.0 * (x * x + y * y)
    roll = tf.atan2(r21, r22)
    pitch = -tf.asin(tf.clip_by_value(r20, -1.0, 1.0))
    yaw = tf.atan2(r10, r00)
    return tf.stack([roll, pitch, yaw], axis=-1)
