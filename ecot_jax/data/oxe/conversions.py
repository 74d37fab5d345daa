"""TensorFlow conversions shared by the per-dataset standardisations: gripper encodings,
state-difference action relabelling and quaternion -> Euler angles.

Everything here works on whole trajectories (leading axis = time) inside `tf.data` maps.
Conventions after conversion: gripper 1.0 = open, 0.0 = closed.

    >>> binarize_gripper_actions(tf.constant([1.0, 0.5, 0.02, 0.3, 0.99])).numpy()
    array([1., 0., 0., 1., 1.], dtype=float32)
"""

from __future__ import annotations

import numpy as np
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
    R = Rz(yaw) Ry(pitch) Rx(roll) (scipy: `Rotation.from_quat(q).as_euler("xyz")`).

    Follows the reference's `tensorflow_graphics` `euler.from_quaternion` step by step (that
    package is not a dependency here): every product and matrix entry is shrunk by (1 - 2 eps),
    r00 / r22 are pushed off zero by 2 eps, and within 1e-6 of gimbal lock (|r20| ~ 1) it
    returns pitch = -sign(r20) pi/2, yaw = 0 and roll = atan2(-s r01, -s r02), where a plain
    atan2 formula would return arbitrary roll / yaw.

        >>> euler_from_quaternion(tf.constant([0.0, 0.7071068, 0.0, 0.7071068])).numpy()  # pitch +90 deg
        array([0.       , 1.5707964, 0.       ], dtype=float32)
    """
    quaternion = tf.cast(quaternion, tf.float32)
    eps = 2.0 * float(np.finfo(np.float32).eps)

    def shrink(value: tf.Tensor) -> tf.Tensor:
        return value * (1.0 - eps)

    def sign(value: tf.Tensor) -> tf.Tensor:  # +1 for 0, never 0
        return tf.where(value >= 0.0, tf.ones_like(value), -tf.ones_like(value))

    x, y, z, w = tf.unstack(quaternion, axis=-1)
    tx, ty, tz = shrink(2.0 * x), shrink(2.0 * y), shrink(2.0 * z)
    r00 = shrink(1.0 - (ty * y + tz * z))
    r10 = shrink(ty * x + tz * w)
    r21 = shrink(tz * y + tx * w)
    r22 = shrink(1.0 - (tx * x + ty * y))
    r20 = shrink(tz * x - ty * w)
    r01 = shrink(ty * x - tz * w)
    r02 = shrink(tz * x + ty * w)

    pitch = -tf.asin(r20)
    cos_sign = sign(tf.cos(pitch))
    r00 = r00 + sign(r00) * eps
    r22 = r22 + sign(r22) * eps
    general = tf.stack(
        [tf.atan2(r21 * cos_sign, r22 * cos_sign), pitch, tf.atan2(r10 * cos_sign, r00 * cos_sign)], axis=-1
    )
    r20_sign = sign(r20)
    r02 = r02 + sign(r02) * eps
    gimbal_roll = tf.atan2(-r20_sign * r01, -r20_sign * r02)
    gimbal = tf.stack([gimbal_roll, -r20_sign * (np.pi / 2.0), tf.zeros_like(gimbal_roll)], axis=-1)
    at_gimbal_lock = tf.abs(tf.abs(r20) - 1.0) < 1.0e-6
    return tf.where(at_gimbal_lock[..., None], gimbal, general)
