import io
import re

import pytest
import rich
from rich.console import Console
from rich.progress import Task, TaskID
from stable_baselines3.common import callbacks

from conftest import TINY_ALGO_KWARGS
from sb3_dbd import DBD
from sb3_dbd.progress import AverageTimeRemainingColumn, ProgressBarCallback, average_time_remaining, update_steps


@pytest.fixture
def terminal(monkeypatch) -> io.StringIO:
    """What rich draws, as on a terminal (tqdm.rich bars, SB3's included, draw on rich's global console)."""
    screen = io.StringIO()
    monkeypatch.setattr(rich, "_console", Console(file=screen, force_terminal=True, width=120))
    return screen


def model(verbose: int = 0) -> DBD:
    kwargs = {**TINY_ALGO_KWARGS, "learning_starts": 50, "train_freq": 50, "gradient_steps": 3}
    return DBD("MlpPolicy", "Pendulum-v1", **kwargs, verbose=verbose, seed=0)


def test_update_phase_has_its_own_bar_when_learn_shows_progress(terminal):
    model().learn(100, progress_bar=True)  # one update phase, after the last env step
    drawn = terminal.getvalue()
    assert "gradient steps" in drawn and "3/3" in drawn  # the bar over the update phase, to its end
    assert "100/100" in drawn  # SB3's bar over env steps


def test_no_update_bar_without_progress_bar(terminal):
    model().learn(100)
    assert terminal.getvalue() == ""


def test_verbose_prints_start_and_end_of_each_update_phase(capsys):
    dbd = model(verbose=1)
    dbd.learn(150)  # update phases after env steps 100 and 150
    out = capsys.readouterr().out
    assert re.findall(r"Update phase at step ([\d,]+): 3 gradient steps", out) == ["100", "150"]
    done = re.findall(r"Update phase done: 3 gradient steps in ([\d.]+) s \(([\d.]+) steps/s\)", out)
    assert len(done) == 2
    assert all(float(seconds) > 0 and float(rate) > 0 for seconds, rate in done)


def test_update_steps_counts_the_steps_and_is_silent_at_verbose_0(capsys):
    quiet = model(verbose=0)
    assert list(update_steps(quiet, 4)) == [0, 1, 2, 3]
    assert list(update_steps(quiet, 0)) == []
    assert capsys.readouterr().out == ""


def test_update_bar_closes_when_a_step_fails(terminal):
    steps = update_steps(model(), 5, show_bar=True)
    with pytest.raises(RuntimeError, match="diverged"):
        for step in steps:
            if step == 1:
                raise RuntimeError("diverged")
    steps.close()
    assert "2/5" not in terminal.getvalue() and "1/5" in terminal.getvalue()


def test_one_step_phase_reads_in_the_singular(capsys):
    dbd = model(verbose=1)
    capsys.readouterr()
    list(update_steps(dbd, 1))
    assert capsys.readouterr().out.splitlines()[0] == "Update phase at step 0: 1 gradient step"


def test_average_time_remaining_is_the_average_rate_so_far():
    assert average_time_remaining(100.0, 250, 1000) == pytest.approx(300.0)  # 2.5 steps/s, 750 steps left
    assert average_time_remaining(40.0, 1000, 1000) == 0.0
    assert average_time_remaining(40.0, 1200, 1000) == 0.0  # never negative
    assert average_time_remaining(0.0, 0, 1000) is None  # nothing done yet: no estimate


def test_time_left_counts_the_update_phases_at_the_average_rate():
    # 100 env steps in 10 s, then a 50 s update phase with no env step: the rate so far is 100 / 60 s.
    before = average_time_remaining(10.0, 100, 400)
    during = average_time_remaining(60.0, 100, 400)
    after = average_time_remaining(70.0, 200, 400)
    assert (before, during, after) == pytest.approx((30.0, 180.0, 70.0))
    assert AverageTimeRemainingColumn().render(_task(elapsed=100.0, completed=250, total=1000)).plain == "0:05:00"
    assert AverageTimeRemainingColumn().render(_task(elapsed=0.0, completed=0, total=1000)).plain == "-:--:--"


def test_learn_shows_the_bar_with_the_average_rate_time_left(terminal):
    dbd = model()
    callback = dbd._init_callback(None, progress_bar=True)
    bars = [c for c in callback.callbacks if isinstance(c, callbacks.ProgressBarCallback)]
    assert [type(bar) for bar in bars] == [ProgressBarCallback]  # ours replaces SB3's, not beside it
    dbd.learn(100, progress_bar=True)
    assert "100/100" in terminal.getvalue()


def _task(elapsed: float, completed: float, total: float) -> Task:
    task = Task(TaskID(0), "env steps", total=total, completed=completed, _get_time=lambda: elapsed)
    task.start_time = 0.0
    return task
