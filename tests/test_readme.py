"""Every command in the README's ```bash blocks runs as written: as is where it takes seconds, else its ``--help`` or
the same command cut to a few steps (:func:`run_readme_command` says which, command by command)."""

import importlib.metadata
import json
import re
import runpy
import shlex
import shutil
import subprocess
import sys
import tomllib
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest

from sb3_dbd import DBD

REPO = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent
MAIN_ENV = "sb3_dbd/cartpole-balance-video-train-v0"
MAIN_RUN = MAIN_ENV.replace("/", "-")
# The main job cut to 200 agent steps with one update of the config's networks.
TINY_TRAIN = ["-n", "200", "--num-threads", "1", "-params", "learning_starts:100", "train_freq:100", "gradient_steps:1"]

#: The README's test command, which .ci/run runs as written: the suite on every core.
TEST_COMMAND = "python -m pytest -q -n auto"


def readme_commands() -> list[list[str]]:
    """Each command of the README's bash blocks as words (``&&`` kept as a word), comments dropped."""
    text = (REPO / "README.md").read_text()
    blocks = re.findall(r"^ *```bash\n(.*?)^ *```", text, flags=re.MULTILINE | re.DOTALL)
    assert blocks, "the README has no ```bash block"
    lines = [line for block in blocks for line in block.replace("\\\n", " ").splitlines()]
    return [words for words in (shlex.split(line, comments=True) for line in lines) if words]


def split_chain(words: list[str]) -> list[list[str]]:
    """``a && b && c`` -> ``[a, b, c]``."""
    parts: list[list[str]] = [[]]
    for word in words:
        if word == "&&":
            parts.append([])
        else:
            parts[-1].append(word)
    return parts


def run(words: list[str], cwd: Path, timeout: int = 300) -> subprocess.CompletedProcess:
    """Run a README command in a subprocess with the test's interpreter and tools (``python``, ``ruff``, ...)."""
    executable = {"python": sys.executable, "python3": sys.executable}.get(words[0], str(BIN / words[0]))
    if words[0] not in ("python", "python3") and not Path(executable).exists():
        executable = shutil.which(words[0]) or words[0]
    env = {"PYTHONPATH": str(REPO), "MUJOCO_GL": "egl", "PATH": f"{BIN}:/usr/bin:/bin", "HOME": str(cwd)}
    result = subprocess.run([executable, *words[1:]], cwd=cwd, capture_output=True, text=True, timeout=timeout, env=env)
    assert result.returncode == 0, f"{shlex.join(words)} failed:\n{result.stdout[-3000:]}\n{result.stderr[-3000:]}"
    return result


def run_here(words: list[str], cwd: Path, monkeypatch, capsys) -> str:
    """
    Run a ``python -m sb3_dbd.zoo ...`` or ``python scripts/<name>.py ...`` README command in this process (what its
    ``__main__`` runs, with ``sys.argv`` set as the shell would; it saves starting an interpreter per command).

    :return: What it printed.
    """
    monkeypatch.chdir(cwd)
    with monkeypatch.context() as patch:
        if words[:3] == ["python", "-m", "sb3_dbd.zoo"]:
            from sb3_dbd.zoo import main

            call = lambda: main(words[3:])  # noqa: E731
        else:
            assert words[0] == "python" and words[1].startswith("scripts/"), words
            patch.syspath_prepend(str(REPO / "scripts"))
            patch.setattr(sys, "argv", words[1:])
            call = lambda: runpy.run_path(str(REPO / words[1]), run_name="__main__")  # noqa: E731
        try:
            call()
        except SystemExit as exit_:
            assert exit_.code in (0, None), f"{shlex.join(words)} exited with {exit_.code}: {capsys.readouterr().err[-2000:]}"
    return capsys.readouterr().out


def check_install(words: list[str], _: Path) -> None:
    """Install steps need the network: check they install what the tests run on instead."""
    if words[:3] == ["python3", "-m", "venv"]:
        assert words[3:] == [".venv"]
    elif words[0] == ".":
        assert words == [".", ".venv/bin/activate"]
    elif words[:3] == ["pip", "install", "-e"]:
        extras = re.fullmatch(r"\.\[(.*)\]", words[3])
        assert extras, words
        declared = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]["optional-dependencies"]
        assert set(extras.group(1).split(",")) <= set(declared)
    elif words[:2] == ["pip", "install"]:
        ((name, version),) = (requirement.split("==") for requirement in words[2:])
        assert importlib.metadata.version(name).split("+")[0] == version  # the torch the suite runs on
    else:
        raise AssertionError(f"unknown install step {shlex.join(words)}")


@pytest.fixture(scope="module")
def workdir(tmp_path_factory) -> Path:
    """A folder laid out like the repository root (configs, scripts) where the README's commands run."""
    root = tmp_path_factory.mktemp("readme")
    for name in ("zoo_configs", "scripts"):
        (root / name).symlink_to(REPO / name)
    return root


@pytest.fixture(scope="module")
def main_job(workdir) -> Path:
    """The README's first command: install steps checked, its training cut to 200 steps, run in ``workdir``."""
    first = readme_commands()[0]
    *install, train = split_chain(first)
    for step in install:
        check_install(step, workdir)
    assert train[:4] == ["python", "-m", "sb3_dbd.zoo", "train"]
    options = dict(zip(train[4::2], train[5::2], strict=False))
    assert options["--env"] == MAIN_ENV and options["--device"] == "cpu" and "--progress" in train
    run([*train, *TINY_TRAIN], workdir)
    return workdir / "logs" / "dbd" / f"{MAIN_RUN}_1"


def test_main_job_trains_and_logs(main_job, workdir):
    info = json.loads((main_job / "run.json").read_text())
    assert info["action_repeat"] == 8 and info["n_timesteps"] == 200 and info["scale"] == "cpu"
    model = DBD.load(main_job / f"{MAIN_RUN}.zip")
    assert model.num_timesteps == 200 and model._n_updates == 1 and model.policy.deter_size == 64
    assert any((workdir / "logs" / "tensorboard").rglob("events.out.tfevents.*"))
    with np.load(main_job / "heldout_evaluations.npz") as data:  # the block's held-out evaluation, at its action repeat
        assert data["timesteps"].tolist() == [200] and np.all(data["ep_lengths"] == 125)
        assert np.all((data["results"] > 0) & (data["results"] <= 1000))


def test_every_readme_command_runs(main_job, workdir, monkeypatch, capsys):
    ran: list[list[str]] = []
    for words in readme_commands()[1:]:
        for command in split_chain(words):
            if command not in ran:  # the test command is in two places
                run_readme_command(command, workdir, main_job, lambda words: run_here(words, workdir, monkeypatch, capsys))
                ran.append(command)
    assert TEST_COMMAND.split() in ran


def run_readme_command(words: list[str], workdir: Path, main_job: Path, python: Callable[[list[str]], str]) -> None:
    """One README command: as written, or ``--help`` and a cut version where it runs long."""
    head = " ".join(words[:4])
    if head == "python -m pytest -q":  # the suite itself, which CI runs as written: here only pytest's --help
        assert " ".join(words) == TEST_COMMAND, "the suite runs on every core (pytest-xdist)"
        assert "usage:" in run([*words, "--help"], REPO).stdout
    elif words[0] == "ruff":
        run(words, REPO)
    elif words[:2] == ["bash", ".ci/run"]:  # installs from scratch: check it parses and runs the README's test command
        run(["bash", "-n", ".ci/run"], REPO)
        assert f"\n{TEST_COMMAND}\n" in (REPO / ".ci" / "run").read_text()
    elif words[0] == "tensorboard":  # a server that runs until stopped
        assert words == ["tensorboard", "--logdir", "logs/tensorboard"]
        run(["tensorboard", "--help"], workdir)
    elif head == "python -m sb3_dbd.zoo train":  # a full-size run: its --help and its YAML block
        assert python([*words[:4], "--help"]).startswith("usage: dbd-train")
        check_zoo_block(words, workdir / "zoo-check")
    elif head in ("python -m sb3_dbd.zoo enjoy", "python -m sb3_dbd.zoo record"):
        python(cut(words, "-n", "20"))
    elif words[:2] == ["python", "scripts/evaluate.py"]:  # 100 episodes: one
        assert "discounted return" in python([*words, "-n", "1"])
    elif words[:2] == ["python", "scripts/record_env.py"]:  # no required argument; a shorter, smaller video
        python([*words, "--steps", "2", "--render-size", "32"])
        assert (workdir / "videos" / "distracted_cartpole.mp4").stat().st_size > 0
    elif words[:2] == ["python", "scripts/run_grid.py"]:  # trains four runs: their commands only
        assert python([*words, "--dry-run"]).count("sb3_dbd.zoo") == 4  # 2 algorithms x 2 seeds
    elif words[:2] == ["python", "scripts/report.py"]:
        runs_root = workdir / words[2]
        if not runs_root.exists():  # the grid above was a dry run: report on the main job's run folder
            shutil.copytree(main_job, runs_root / "dbd" / "seed_0")
        python(words)
        assert (runs_root / "report" / "report.md").exists()
    else:
        raise AssertionError(f"no test for the README command {shlex.join(words)}: add it to run_readme_command")


def cut(words: list[str], flag: str, value: str) -> list[str]:
    """``words`` with ``flag``'s value replaced."""
    words = list(words)
    words[words.index(flag) + 1] = value
    return words


def check_zoo_block(words: list[str], folder: Path) -> None:
    """The command's config has a block for its env that the zoo accepts (a GPU-sized run is too long here)."""
    import argparse

    from sb3_dbd.zoo import ExperimentManager, register

    options = dict(zip(words[4::2], words[5::2], strict=False))
    assert options["--device"] in ("cpu", "cuda") and (REPO / options["--conf-file"]).is_file()
    register()
    config = str(REPO / options["--conf-file"])
    manager = ExperimentManager(argparse.Namespace(), options["--algo"], options["--env"], str(folder), config=config)
    hyperparams, _ = manager.read_hyperparameters()
    manager._preprocess_hyperparams(hyperparams)  # raises ZooConfigError on a bad block
