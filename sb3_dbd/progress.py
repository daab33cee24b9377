"""Progress of training: the env-step bar and the update phase.

SB3's progress bar counts env steps, so it reaches 100 % before the last round of gradient steps and stands still
while any round runs. :func:`update_steps` shows that phase: a second bar over its gradient steps when ``learn()`` was
called with ``progress_bar=True`` (or with :class:`ProgressBarCallback` among its callbacks, as ``sb3_dbd.zoo train
--progress`` does), and a line when it starts and ends at ``verbose >= 1``. The env-step bar
(:class:`ProgressBarCallback`) gives the time left at the run's average rate, update phases included, rather than
rich's rate over the last seconds, which swings between a round of env steps and a round of updates.
"""

from __future__ import annotations

import contextlib
import datetime
import time
from collections.abc import Iterator

from rich.progress import (
    BarColumn,
    MofNCompleteColumn,
    Progress,
    ProgressColumn,
    Task,
    TextColumn,
    TimeElapsedColumn,
    TimeRemainingColumn,
)
from rich.text import Text
from stable_baselines3.common import callbacks
from stable_baselines3.common.base_class import BaseAlgorithm
from tqdm.rich import tqdm

__all__ = ["AverageTimeRemainingColumn", "ProgressBarCallback", "average_time_remaining", "update_steps"]


def average_time_remaining(elapsed: float, completed: float, total: float) -> float | None:
    """
    Seconds left if the rest runs at the average rate so far: ``elapsed · (total − completed) / completed``.

    :return: The seconds, or ``None`` before anything is completed.
    """
    if completed <= 0 or elapsed <= 0:
        return None
    return elapsed * max(total - completed, 0.0) / completed


class AverageTimeRemainingColumn(ProgressColumn):
    """A rich column: the time left at the task's average rate since it started (:func:`average_time_remaining`)."""

    def render(self, task: Task) -> Text:
        seconds = None if task.total is None else average_time_remaining(task.elapsed or 0.0, task.completed, task.total)
        text = "-:--:--" if seconds is None else str(datetime.timedelta(seconds=round(seconds)))
        return Text(text, style="progress.remaining")


class ProgressBarCallback(callbacks.ProgressBarCallback):
    """
    SB3's env-step bar, with the time left at the run's average rate (:class:`AverageTimeRemainingColumn`), and the
    bar over each update phase of a DBD or Dreamer model while training runs (:func:`update_steps`).

    ``learn(progress_bar=True)`` adds it; passed as a callback (as rl_zoo3's ``--progress`` does, through
    :mod:`sb3_dbd.zoo`) it shows the same two bars. Closing it twice (at the end of training, then by a caller that
    cleans up after Ctrl-C) is harmless.
    """

    _update_bar_was: bool | None = None

    def _on_training_start(self) -> None:
        if hasattr(self.model, "_show_update_bar"):  # set by DBD.learn, read by DBD.train
            self._update_bar_was = self.model._show_update_bar
            self.model._show_update_bar = True
        columns = (
            "[progress.percentage]{task.percentage:>4.0f}%",
            BarColumn(bar_width=None),
            MofNCompleteColumn(),
            "[",
            TimeElapsedColumn(),
            "<",
            AverageTimeRemainingColumn(),
            "]",
        )
        self.pbar = tqdm(total=self.locals["total_timesteps"] - self.model.num_timesteps, progress=columns)

    def _on_rollout_end(self) -> None:
        # Drawn now: tqdm redraws at most every 0.1 s, and an update phase may follow, with no step to redraw it.
        self.pbar.refresh()

    def _on_training_end(self) -> None:
        if hasattr(self, "pbar"):  # not there when training failed before it started
            super()._on_training_end()  # tqdm's close draws the last state once; a closed bar ignores it
        if self._update_bar_was is not None:
            self.model._show_update_bar = self._update_bar_was
            self._update_bar_was = None


def update_steps(model: BaseAlgorithm, gradient_steps: int, show_bar: bool = False) -> Iterator[int]:
    """
    ``range(gradient_steps)``, reporting the update phase while it runs.

    :param model: The algorithm whose ``train()`` loops; its ``verbose`` and ``num_timesteps`` are read.
    :param gradient_steps: Number of gradient steps of this ``train()`` call.
    :param show_bar: Show a progress bar over the gradient steps (``learn(progress_bar=True)``).
    :return: The step indices ``0 .. gradient_steps - 1``.
    """
    verbose = model.verbose >= 1
    steps = f"{gradient_steps} gradient step{'s' * (gradient_steps != 1)}"
    if verbose:
        print(f"Update phase at step {model.num_timesteps:,}: {steps}")
    progress = _progress() if show_bar else contextlib.nullcontext()
    start = time.perf_counter()
    with progress:
        task = progress.add_task("gradient steps", total=gradient_steps) if show_bar else None
        for step in range(gradient_steps):
            yield step
            if show_bar:
                progress.update(task, advance=1, refresh=True)  # drawn now: a step takes longer than a redraw
    if verbose:
        seconds = time.perf_counter() - start
        rate = gradient_steps / seconds if seconds > 0 else float("inf")
        print(f"Update phase done: {steps} in {seconds:.2f} s ({rate:.2f} steps/s)")


def _progress() -> Progress:
    """A transient bar, drawn below SB3's env-step bar (rich nests live displays)."""
    return Progress(
        TextColumn("{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TimeElapsedColumn(),
        TextColumn("<"),
        TimeRemainingColumn(),
        transient=True,
    )
