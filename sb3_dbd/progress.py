"""Progress of the update phase: the gradient steps that one ``train()`` call runs after a round of env steps.

SB3's progress bar counts env steps, so it reaches 100 % before the last round of gradient steps and stands still
while any round runs. :func:`update_steps` shows that phase: a second bar over its gradient steps when ``learn()`` was
called with ``progress_bar=True``, and a line when it starts and ends at ``verbose >= 1``.
"""

from __future__ import annotations

import contextlib
import time
from collections.abc import Iterator

from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn
from stable_baselines3.common.base_class import BaseAlgorithm

__all__ = ["update_steps"]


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
        print(f"Update phase done: {steps} in {seconds:.1f} s ({rate:.2f} steps/s)")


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
