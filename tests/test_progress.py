import io
import re

import pytest
import rich
from rich.console import Console

from conftest import TINY_ALGO_KWARGS
from sb3_dbd import DBD
from sb3_dbd.progress import update_steps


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
