"""DeepMind Control suite tasks: construction, seeding, action repeat, observations and ground-truth state."""

from __future__ import annotations

from collections import OrderedDict
from typing import NamedTuple

import mujoco
import numpy as np
from dm_control import suite

# Short domain names used in the ``sb3_dbd/...`` ids, mapped to dm_control's names.
DOMAIN_ALIASES: dict[str, str] = {"cup": "ball_in_cup"}


class RepeatResult(NamedTuple):
    """Outcome of one agent step (``action_repeat`` environment steps).

    :param reward: sum of the rewards of the repeated environment steps
    :param terminated: the task reached a terminal state (dm_control ``discount == 0``)
    :param truncated: the episode hit the task's time limit
    :param n_steps: number of environment steps actually taken (less than ``action_repeat`` if the episode ended)
    """

    reward: float
    terminated: bool
    truncated: bool
    n_steps: int


def resolve_domain(domain: str) -> str:
    """
    Map a short domain name (``"cup"``) to the dm_control suite name (``"ball_in_cup"``).

    :param domain: domain name, short or dm_control spelling
    :return: the dm_control domain name
    """
    return DOMAIN_ALIASES.get(domain, domain)


def state_names(model: mujoco.MjModel) -> tuple[str, ...]:
    """
    Names of the entries of :meth:`DMCTask.state`: ``qpos:<joint>``, then ``qvel:<joint>``, then ``act:<actuator>``.

    Joints with several coordinates (ball, free) get a ``[i]`` suffix.

    :param model: the MuJoCo model
    :return: one name per state entry, length ``nq + nv + na``
    """
    qpos_names = [""] * model.nq
    qvel_names = [""] * model.nv
    for joint in range(model.njnt):
        name = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_JOINT, joint) or f"joint{joint}"
        _fill_names(qpos_names, name, model.jnt_qposadr[joint], _joint_size(model, joint, qpos=True))
        _fill_names(qvel_names, name, model.jnt_dofadr[joint], _joint_size(model, joint, qpos=False))
    act_names = []
    for actuator in range(model.nu):
        if model.actuator_actadr[actuator] >= 0:
            name = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_ACTUATOR, actuator) or f"actuator{actuator}"
            act_names.extend([f"act:{name}"] * int(model.actuator_actnum[actuator]))
    return (*(f"qpos:{n}" for n in qpos_names), *(f"qvel:{n}" for n in qvel_names), *act_names)


def _joint_size(model: mujoco.MjModel, joint: int, *, qpos: bool) -> int:
    joint_type = model.jnt_type[joint]
    if joint_type == mujoco.mjtJoint.mjJNT_FREE:
        return 7 if qpos else 6
    if joint_type == mujoco.mjtJoint.mjJNT_BALL:
        return 4 if qpos else 3
    return 1


def _fill_names(names: list[str], joint_name: str, start: int, size: int) -> None:
    for i in range(size):
        names[start + i] = joint_name if size == 1 else f"{joint_name}[{i}]"


class DMCTask:
    """
    A dm_control suite task stepped with action repeat.

    Actions are expected in ``[-1, 1]`` and rescaled to the task's action bounds (identical for the suite
    tasks, which already use ``[-1, 1]``). Episodes end with the suite's own time limit (1000 environment steps
    for every suite task), reported as truncation; a ``discount == 0`` final step is reported as termination.

    :param domain: dm_control domain (``"cartpole"``, ``"walker"``, ..., or the short ``"cup"``)
    :param task: task of that domain (``"swingup"``, ``"walk"``, ...)
    :param action_repeat: environment steps per agent step; rewards are summed over them
    :param seed: seed of the task's random state (initial states, targets); ``None`` draws a random one
    """

    def __init__(self, domain: str, task: str, *, action_repeat: int = 2, seed: int | None = None) -> None:
        if action_repeat < 1:
            raise ValueError(f"action_repeat must be a positive integer, got {action_repeat}")
        self.domain = resolve_domain(domain)
        self.task = task
        if (self.domain, task) not in suite.ALL_TASKS:
            known = ", ".join(f"{d}-{t}" for d, t in suite.ALL_TASKS)
            raise ValueError(f"Unknown dm_control task {domain!r}-{task!r}; expected one of: {known}")
        self.action_repeat = action_repeat
        self._env = suite.load(self.domain, task, task_kwargs={"random": seed})
        spec = self._env.action_spec()
        self.action_shape: tuple[int, ...] = tuple(spec.shape)
        self._action_low = np.asarray(spec.minimum, dtype=np.float64)
        self._action_high = np.asarray(spec.maximum, dtype=np.float64)
        self._unit_bounds = bool(np.all(self._action_low == -1.0) and np.all(self._action_high == 1.0))
        self.state_names = state_names(self.model)
        self._last_step_was_final = True
        self._observation: OrderedDict[str, np.ndarray] | None = None

    @property
    def physics(self):
        """The dm_control ``Physics`` of the task."""
        return self._env.physics

    @property
    def model(self) -> mujoco.MjModel:
        """The underlying ``mujoco.MjModel``."""
        return self._env.physics.model.ptr

    @property
    def data(self) -> mujoco.MjData:
        """The underlying ``mujoco.MjData``."""
        return self._env.physics.data.ptr

    @property
    def control_timestep(self) -> float:
        """Seconds of simulated time per environment step."""
        return float(self._env.control_timestep())

    def seed(self, seed: int) -> None:
        """
        Replace the task's random state (used by ``initialize_episode`` for initial states and targets).

        :param seed: the new seed
        """
        # dm_control exposes the task random state read-only; suite.load(task_kwargs={"random": seed}) sets
        # the same attribute, so this matches a freshly loaded task with that seed.
        self._env.task._random = np.random.RandomState(seed)

    def reset(self) -> None:
        """Start a new episode."""
        self._observation = self._env.reset().observation
        self._last_step_was_final = False

    def step(self, action: np.ndarray) -> RepeatResult:
        """
        Apply ``action`` for ``action_repeat`` environment steps (fewer if the episode ends).

        :param action: action in ``[-1, 1]``, shape ``action_shape``; clipped to that range
        :return: summed reward and episode-end flags
        """
        if self._last_step_was_final:
            raise RuntimeError("The episode is over (or never started): call reset() before step()")
        scaled = self._scale_action(action)
        reward = 0.0
        for n_steps in range(1, self.action_repeat + 1):
            time_step = self._env.step(scaled)
            self._observation = time_step.observation
            reward += float(time_step.reward or 0.0)
            if time_step.last():
                self._last_step_was_final = True
                terminated = time_step.discount == 0.0
                return RepeatResult(reward, bool(terminated), not terminated, n_steps)
        return RepeatResult(reward, False, False, self.action_repeat)

    def observation_spec(self) -> OrderedDict:
        """
        The task's observation spec: ``{key: dm_env.specs.Array}`` in the task's own key order.

        :return: the spec of :meth:`observation`
        """
        return self._env.observation_spec()

    def observation(self) -> OrderedDict[str, np.ndarray]:
        """
        The task's own observation of the latest time step (e.g. cartpole's ``position`` and ``velocity``).

        :return: ``{key: array}`` in the order of :meth:`observation_spec`, as the last ``reset()`` or environment
            step returned it
        """
        if self._observation is None:
            raise RuntimeError("No observation yet: call reset() first")
        return self._observation

    def flat_observation(self) -> np.ndarray:
        """
        :meth:`observation` as one float32 vector: its entries in the order of :meth:`observation_spec`, each
        flattened in C order (the vector the ``...-state-...`` ids observe).

        :return: float32 array of shape ``(sum of the entries' sizes,)``
        """
        observation = self.observation()
        return np.concatenate([np.asarray(observation[key], dtype=np.float32).ravel() for key in self.observation_spec()])

    def state(self) -> np.ndarray:
        """
        Ground-truth physical state ``[qpos, qvel, act]`` (names in :attr:`state_names`).

        For cartpole: ``[cart position, pole angle, cart velocity, pole angular velocity]``.

        :return: float64 array of shape ``(nq + nv + na,)``
        """
        data = self.data
        return np.concatenate([data.qpos, data.qvel, data.act]).astype(np.float64)

    def _scale_action(self, action: np.ndarray) -> np.ndarray:
        action = np.clip(np.asarray(action, dtype=np.float64).reshape(self.action_shape), -1.0, 1.0)
        if self._unit_bounds:  # the suite's tasks: pass the action through unchanged
            return action
        return self._action_low + (action + 1.0) * 0.5 * (self._action_high - self._action_low)
