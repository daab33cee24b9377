"""
Checks of what :class:`~sb3_dbd.DBD` is given: keyword arguments (a typo gets a "did you mean"), the range of every
hyperparameter (run by the constructor; each error names the argument, its valid range and the value given), the
memory one update needs at least, and finite losses and parameters: an update that would leave a parameter NaN or
inf is undone.
"""

import difflib
import functools
import inspect
from collections.abc import Collection, Iterable, Iterator, Sequence
from contextlib import contextmanager
from typing import Any

import numpy as np
import torch as th
from stable_baselines3.common.off_policy_algorithm import OffPolicyAlgorithm
from torch import nn

from sb3_dbd.bisimulation import BISIM_LATENTS, BISIM_PAIRINGS
from sb3_dbd.buffers import available_memory
from sb3_dbd.type_aliases import SequenceReplayBufferSamples

__all__ = [
    "CheckedKeywords",
    "check_finite_losses",
    "check_policy_kwargs",
    "check_ranges",
    "check_update_memory",
    "is_finite_number",
    "is_integer",
    "keyword_parameters",
    "require",
    "undone_unless_finite",
    "unknown_key",
    "unknown_keys_message",
]

#: The largest learning rate accepted: the largest default of torch's optimizers (Adadelta's). An Adam step moves
#: each weight by about the learning rate, so beyond it one step moves the weights further than their own scale.
MAX_LEARNING_RATE = 1.0
#: Values of ``progress_remaining`` (1 at the start of ``learn``, 0 at its end) at which schedules are checked.
SCHEDULE_PROGRESS = tuple(np.linspace(1.0, 0.0, 21).tolist())
#: Policy constructor arguments that the algorithm passes itself.
POLICY_ARGUMENTS = ("self", "observation_space", "action_space", "lr_schedule")
#: Policy constructor arguments that the algorithm sets from its own arguments of the same name.
ALGORITHM_POLICY_ARGUMENTS = ("actor_learning_rate", "critic_learning_rate", "auxiliary_losses")


#: The most updates per round for each entry the replay buffer can hold (``gradient_steps <= 1000 * buffer_size``).
MAX_UPDATES_PER_ENTRY = 1000


@functools.cache
def keyword_parameters(cls: type) -> dict[str, inspect.Parameter]:
    """
    The keyword arguments ``cls(...)`` takes, following ``**kwargs`` up the class hierarchy (a subclass's parameter
    comes first, with its default).
    """
    parameters: dict[str, inspect.Parameter] = {}
    for klass in cls.__mro__:
        init = klass.__dict__.get("__init__")
        if init is None:
            continue
        signature = inspect.signature(init).parameters.values()
        for parameter in signature:
            if parameter.kind in (parameter.POSITIONAL_OR_KEYWORD, parameter.KEYWORD_ONLY):
                parameters.setdefault(parameter.name, parameter)
        if not any(parameter.kind == parameter.VAR_KEYWORD for parameter in signature):
            break
    parameters.pop("self", None)
    return parameters


def unknown_key(key: str, valid: Sequence[str]) -> str:
    """``"unknown key 'x'"``, with ``" (did you mean 'y'?)"`` when ``valid`` holds a close match."""
    close = difflib.get_close_matches(key, valid, n=1)
    return f"unknown key '{key}'" + (f" (did you mean '{close[0]}'?)" if close else "")


def unknown_keys_message(given: Iterable[str], valid: Collection[str]) -> str | None:
    """
    What is wrong with the keys of ``given`` that are not in ``valid`` (each with its close match), and the valid keys
    where a key has none; ``None`` if every key is valid.
    """
    problems = [unknown_key(key, sorted(valid)) for key in sorted(set(given) - set(valid))]
    if not problems:
        return None
    listing = "" if all("did you mean" in problem for problem in problems) else f" Valid keys: {', '.join(sorted(valid))}."
    return "; ".join(problems) + "." + listing


class CheckedKeywords:
    """
    A class whose constructor refuses a keyword it does not take with a ``TypeError`` that names the close match
    (``DBD(..., bisim_coeff=0.1)``: did you mean ``bisim_coef``?); it comes first among the bases.
    """

    def __new__(cls, *args: Any, **kwargs: Any):
        problems = unknown_keys_message(kwargs, keyword_parameters(cls))
        if problems:
            raise TypeError(f"{cls.__name__}() got an unexpected keyword argument: {problems}")
        return super().__new__(cls)


def check_policy_kwargs(policy_class: type, policy_kwargs: dict[str, Any]) -> None:
    """
    Refuse ``policy_kwargs`` that ``policy_class`` does not take (with a close match), and those the algorithm passes
    itself.

    :raises TypeError: Naming each unknown key, its close match and the valid keys.
    :raises ValueError: For an argument of the algorithm given in ``policy_kwargs``.
    """
    for name in ALGORITHM_POLICY_ARGUMENTS:
        if name in policy_kwargs:
            raise ValueError(f"Set {name} on the algorithm, not in policy_kwargs")
    valid = set(keyword_parameters(policy_class)) - {*POLICY_ARGUMENTS, *ALGORITHM_POLICY_ARGUMENTS, "use_decoder"}
    problems = unknown_keys_message(policy_kwargs, valid)
    if problems:
        raise TypeError(f"Invalid policy_kwargs for {policy_class.__name__}: {problems}")


def is_integer(value: Any) -> bool:
    """An ``int`` or NumPy integer, not a ``bool``."""
    return isinstance(value, int | np.integer) and not isinstance(value, bool)


def is_finite_number(value: Any) -> bool:
    """A finite real number (not a ``bool``)."""
    return isinstance(value, int | float | np.integer | np.floating) and not isinstance(value, bool) and np.isfinite(value)


def require(valid: bool, name: str, value: Any, expected: str) -> None:
    """Raise a ``ValueError`` naming the hyperparameter, its valid range and the value given, unless ``valid``."""
    if not valid:
        raise ValueError(f"{name} must be {expected}, got {value!r}")


def check_ranges(algo: OffPolicyAlgorithm) -> None:
    """
    The range of every numeric hyperparameter, each error naming the argument and its valid range;
    ``sequence_length`` first, as other checks compare with it.
    """
    for name, minimum in (
        ("sequence_length", 2),
        ("batch_size", 1),
        ("buffer_size", 1),
        ("learning_starts", 0),
        ("imagination_horizon", 1),
        ("target_update_interval", 1),
    ):
        value = getattr(algo, name)
        require(is_integer(value) and value >= minimum, name, value, f"an integer >= {minimum}")
    size = algo.buffer_size
    # A larger batch only repeats windows; a round of more than MAX_UPDATES_PER_ENTRY updates per entry the buffer can
    # hold is a typo, not a schedule (and a round that never ends).
    batch = algo.batch_size
    require(batch <= size, "batch_size", batch, f"at most buffer_size={size} (windows are drawn from its entries)")
    steps, most = algo.gradient_steps, MAX_UPDATES_PER_ENTRY * size
    require(
        is_integer(steps) and (1 <= steps <= most or steps == -1),
        "gradient_steps",
        steps,
        f"an integer in [1, {most}] (updates per round, at most {MAX_UPDATES_PER_ENTRY} per entry of "
        f"buffer_size={size}), or -1",
    )
    require(
        is_integer(algo._stats_window_size) and algo._stats_window_size >= 1,
        "stats_window_size",
        algo._stats_window_size,
        "an integer >= 1 (the number of episodes the logged rollout means average over)",
    )
    _check_train_freq(algo)
    for name in (
        "kl_free_nats",
        "kl_coef",
        "reward_coef",
        "bisim_coef",
        "reconstruction_coef",
        "bisim_reward_scale",
        "actor_entropy_coef",
        "exploration_noise",
    ):
        value = getattr(algo, name)
        require(is_finite_number(value) and value >= 0, name, value, "a finite number >= 0")
    _check_learning_rate(algo.learning_rate, "learning_rate", schedule=True)
    for name in ("actor_learning_rate", "critic_learning_rate"):
        _check_learning_rate(getattr(algo, name), name)
    norm = algo.max_grad_norm
    require(is_finite_number(norm) and norm > 0, "max_grad_norm", norm, "a finite number > 0 (the clip of the gradient norm)")
    for name, low, high, expected in (
        ("gamma", 0.0, 1.0, "in [0, 1]"),
        ("td_lambda", 0.0, 1.0, "in [0, 1]"),
        ("kl_balance", 0.0, 1.0, "in [0, 1]"),
    ):
        value = getattr(algo, name)
        require(is_finite_number(value) and low <= value <= high, name, value, expected)
    require(is_finite_number(algo.tau) and 0.0 < algo.tau <= 1.0, "tau", algo.tau, "in (0, 1]")
    decay = algo.return_scale_decay
    require(is_finite_number(decay) and 0.0 <= decay < 1.0, "return_scale_decay", decay, "in [0, 1)")
    if algo.bisim_gamma is not None:
        require(
            is_finite_number(algo.bisim_gamma) and 0.0 <= algo.bisim_gamma < 1.0,
            "bisim_gamma",
            algo.bisim_gamma,
            "in [0, 1) or None",
        )
    elif algo.bisim_coef > 0 and algo.gamma == 1.0:
        raise ValueError(
            "gamma=1 cannot be the discount of the bisimulation metric (it must be in [0, 1) there): "
            "set bisim_gamma < 1 or gamma < 1"
        )
    _check_bisimulation_choices(algo)


def _check_bisimulation_choices(algo: OffPolicyAlgorithm) -> None:
    """The bisimulation term's settings among their choices (``bisim_pairing``, ``bisim_latent``)."""
    for name, choices in (("bisim_pairing", BISIM_PAIRINGS), ("bisim_latent", BISIM_LATENTS)):
        value = getattr(algo, name)
        require(isinstance(value, str) and value in choices, name, value, f"one of {choices}")


def _check_learning_rate(rate: Any, name: str, schedule: bool = False) -> None:
    """
    A learning rate in ``[0, MAX_LEARNING_RATE]`` (0: rl_zoo3's enjoy loads models with ``learning_rate=0``); where
    ``schedule`` allows one, a schedule is checked at every ``progress_remaining`` of :data:`SCHEDULE_PROGRESS`.
    """
    expected = f"a finite number in [0, {MAX_LEARNING_RATE:g}]"
    if callable(rate) and not schedule:
        raise ValueError(f"{name} must be {expected} (a constant: only learning_rate takes a schedule), got {rate!r}")
    values = [(rate(progress), progress) for progress in SCHEDULE_PROGRESS] if callable(rate) else [(rate, None)]
    for value, progress in values:
        if is_finite_number(value) and 0 <= value <= MAX_LEARNING_RATE:
            continue
        if progress is not None:
            expected += " at every progress_remaining in [0, 1] (1 at the start of learn(), 0 at its end)"
        got = f"{value!r}" if progress is None else f"{value!r} at progress_remaining={progress:g} from {rate!r}"
        why = (
            f": {MAX_LEARNING_RATE:g} is the largest default of torch's optimizers, and one Adam step moves each "
            "weight by about the learning rate, so a larger one moves the weights further than their own scale"
        )
        too_large = is_finite_number(value) and value > MAX_LEARNING_RATE
        raise ValueError(f"{name} must be {expected}, got {got}" + (why if too_large else ""))


def _check_train_freq(algo: OffPolicyAlgorithm) -> None:
    frequency = algo.train_freq
    unit = "step"
    if isinstance(frequency, tuple) and len(frequency) == 2:
        frequency, unit = frequency
        unit = getattr(unit, "value", unit)  # SB3's TrainFrequencyUnit, once converted (a loaded model)
    require(
        is_integer(frequency) and frequency >= 1 and unit in ("step", "episode"),
        "train_freq",
        algo.train_freq,
        'an integer >= 1 or a tuple (n >= 1, "step" | "episode")',
    )


def check_update_memory(algo: OffPolicyAlgorithm) -> None:
    """
    Refuse a ``batch_size``, ``sequence_length`` and ``imagination_horizon`` whose update cannot fit in the memory
    available (host memory, or the free memory of the CUDA device): the check uses a lower bound of what one update
    holds at once, the batch's observations as float32 and the imagined model states, so it refuses only updates that
    cannot run.

    :param algo: The algorithm (its hyperparameters are in range), before its policy is built.
    """
    defaults = keyword_parameters(algo.policy_class)
    deter_size, stoch_size = (
        algo.policy_kwargs.get(name, defaults[name].default if name in defaults else None)
        for name in ("deter_size", "stoch_size")
    )
    if not all(is_integer(size) and size >= 1 for size in (deter_size, stoch_size)):
        return  # the policy reports them
    windows = algo.batch_size * algo.sequence_length
    observations = windows * int(np.prod(algo.observation_space.shape)) * 4
    imagined = (algo.imagination_horizon + 1) * windows * (deter_size + stoch_size) * 4
    available = _available_memory(algo.device)
    if available is None or observations + imagined <= available:
        return
    raise ValueError(
        f"One update needs at least {(observations + imagined) / 1e9:.3g} GB, more than the {available / 1e9:.3g} GB "
        f"of memory available on {algo.device}: {observations / 1e9:.3g} GB for the batch_size x sequence_length = "
        f"{windows} observations as float32 and {imagined / 1e9:.3g} GB for the (imagination_horizon + 1) x {windows} "
        f"imagined states of deter_size + stoch_size = {deter_size + stoch_size} floats. Lower batch_size "
        f"({algo.batch_size}), sequence_length ({algo.sequence_length}) or imagination_horizon "
        f"({algo.imagination_horizon})."
    )


def _available_memory(device: th.device) -> int | None:
    """Bytes free on ``device``: the CUDA device's free memory, else the host's available memory."""
    if device.type == "cuda":
        return int(th.cuda.mem_get_info(device)[0])
    return available_memory()


@contextmanager
def undone_unless_finite(module: nn.Module, optimizers: Sequence[th.optim.Optimizer], update: int) -> Iterator[None]:
    """
    Run one update of ``module``'s parameters by ``optimizers``; if it raises, or leaves a parameter or buffer of
    ``module`` NaN or inf, put the parameters, buffers and optimizer states back as they were before it.

    The snapshot costs a copy of the parameters and optimizer states per update (for Adam, three times the
    parameters' memory), and the check one synchronisation with the device.

    :param module: The module holding every tensor the update changes (the policy).
    :param optimizers: The optimizers that step in the update.
    :param update: Number of the update (1-based), for the message.
    :raises ValueError: Naming the first non-finite parameter, after the restore.
    """
    tensors = dict(module.named_parameters())
    tensors.update(module.named_buffers())
    saved = [tensor.detach().clone() for tensor in tensors.values()]
    states = [_copy_state(optimizer) for optimizer in optimizers]
    try:
        yield
        finite = th.stack([th.isfinite(tensor).all() for tensor in tensors.values()])
        if bool(finite.all()):
            return
        name = list(tensors)[int(th.argmin(finite.int()))]
        raise ValueError(
            f"Update {update} made {name} non-finite (NaN or inf) although its losses were finite: the parameters and "
            "optimizer states were restored to their values before it. Try a lower learning rate, a smaller "
            "max_grad_norm or bisim_coef."
        )
    except BaseException:
        with th.no_grad():
            for tensor, value in zip(tensors.values(), saved, strict=True):
                tensor.copy_(value)
        for optimizer, state in zip(optimizers, states, strict=True):
            _restore_state(optimizer, state)
        raise


def _copy_state(optimizer: th.optim.Optimizer) -> dict[th.Tensor, dict[str, Any]]:
    """A copy of the per-parameter state of ``optimizer`` (e.g. Adam's step and moments)."""
    return {
        parameter: {key: value.clone() if isinstance(value, th.Tensor) else value for key, value in state.items()}
        for parameter, state in optimizer.state.items()
    }


def _restore_state(optimizer: th.optim.Optimizer, saved: dict[th.Tensor, dict[str, Any]]) -> None:
    """Put back the state :func:`_copy_state` copied, in place where a tensor is kept (compiled steps hold them)."""
    for parameter in list(optimizer.state):
        if parameter not in saved:
            del optimizer.state[parameter]  # it had no state before the update
    for parameter, values in saved.items():
        state = optimizer.state[parameter]
        for key, value in values.items():
            if isinstance(value, th.Tensor) and isinstance(state.get(key), th.Tensor) and state[key].shape == value.shape:
                state[key].copy_(value)
            else:
                state[key] = value


def check_finite_losses(losses: dict[str, th.Tensor], update: int, batch: SequenceReplayBufferSamples | None = None) -> None:
    """
    Raise a ``ValueError`` if a loss is NaN or inf, before any parameter is changed; the message blames the inputs when
    ``batch`` (the sampled windows) holds non-finite values, else the optimisation.

    :param losses: Scalar losses by name.
    :param update: Number of the update (1-based), for the message.
    :param batch: The windows the losses were computed on.
    """
    values = th.stack([loss.detach().float() for loss in losses.values()])
    if bool(th.isfinite(values).all()):
        return
    bad = [f"{name}={value:.4g}" for name, value in zip(losses, values.tolist(), strict=True) if not np.isfinite(value)]
    message = f"Non-finite loss at update {update}: {', '.join(bad)}. Parameters were not updated. "
    fields = ("observations", "actions", "rewards")
    inputs = [] if batch is None else [name for name in fields if not bool(th.isfinite(getattr(batch, name).float()).all())]
    if inputs:
        raise ValueError(
            message + f"The inputs were non-finite: the sampled {' and '.join(inputs)} hold NaN or inf. Check what "
            "the replay buffer was filled or normalised with (e.g. VecNormalize statistics, a loaded buffer)."
        )
    raise ValueError(message + "The inputs were finite: try a lower learning rate, a smaller bisim_coef or max_grad_norm.")
