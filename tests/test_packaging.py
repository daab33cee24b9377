"""The wheel as a user installs it: the package, its subpackages and the zoo configs, usable outside the clone."""

import os
import site
import subprocess
import sys
import sysconfig
import zipfile
from pathlib import Path

import pytest

try:
    import tomllib
except ImportError:  # Python 3.10
    tomllib = None

REPO = Path(__file__).resolve().parents[1]


def test_the_package_list_names_every_package_of_the_source():
    if tomllib is None:
        pytest.skip("tomllib needs Python 3.11")
    settings = tomllib.loads((REPO / "pyproject.toml").read_text())["tool"]["setuptools"]
    source = sorted(".".join(path.parent.relative_to(REPO).parts) for path in (REPO / "sb3_dbd").rglob("__init__.py"))
    assert sorted(settings["packages"]) == sorted([*source, "sb3_dbd.zoo_configs"])
    assert settings["package-dir"] == {"sb3_dbd.zoo_configs": "zoo_configs"}


@pytest.fixture(scope="module")
def wheel(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("wheel")
    command = [sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", "--no-build-isolation", "-w", str(out), str(REPO)]
    subprocess.run(command, check=True, capture_output=True, timeout=300)
    (path,) = out.glob("sb3_dbd-*.whl")
    return path


def test_the_wheel_carries_the_zoo_configs_once(wheel):
    with zipfile.ZipFile(wheel) as archive:
        names = archive.namelist()
        configs = sorted(name for name in names if name.endswith(".yml"))
        assert configs == [f"sb3_dbd/zoo_configs/{path.name}" for path in sorted((REPO / "zoo_configs").glob("*.yml"))]
        for name in configs:
            assert archive.read(name) == (REPO / "zoo_configs" / Path(name).name).read_bytes()
        assert "sb3_dbd/envs/__init__.py" in names and "sb3_dbd/py.typed" in names
        assert not any(name.startswith(("tests/", "scripts/", "zoo_configs/")) for name in names)


def test_a_fresh_install_of_the_wheel_trains_from_a_packaged_config_outside_the_clone(wheel, tmp_path):
    venv = tmp_path / "venv"
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(venv)], check=True, timeout=120)
    python = venv / "bin" / "python"
    target = subprocess.run(
        [str(python), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
        check=True, capture_output=True, text=True,
    ).stdout.strip()  # fmt: skip
    install = [sys.executable, "-m", "pip", "--python", str(python), "install", "-q", "--no-deps", str(wheel)]
    subprocess.run(install, check=True, capture_output=True, timeout=300)
    # The dependencies from this environment, after the fresh site-packages (no editable finder comes with them).
    dependencies = [*site.getsitepackages(), sysconfig.get_paths()["purelib"]]
    (Path(target) / "dependencies.pth").write_text("\n".join(dict.fromkeys(dependencies)) + "\n")
    work = tmp_path / "elsewhere"
    work.mkdir()
    env = {key: value for key, value in os.environ.items() if key != "PYTHONPATH"}
    env.update(MUJOCO_GL=env.get("MUJOCO_GL", "egl"), OMP_NUM_THREADS="1")
    where = subprocess.run(
        [str(python), "-c", "import sb3_dbd; print(sb3_dbd.__file__)"], cwd=work, env=env, check=True,
        capture_output=True, text=True,
    ).stdout.strip()  # fmt: skip
    assert Path(where).is_relative_to(target), where
    train = [str(python), "-m", "sb3_dbd.zoo", "train", "--algo", "dbd", "--env", "Pendulum-v1", "--conf-file", "dbd_cpu"]
    tiny = ["learning_starts:50", "train_freq:50", "gradient_steps:1", "batch_size:4", "sequence_length:8"]
    result = subprocess.run(
        [*train, "-n", "60", "--eval-freq", "-1", "--num-threads", "1", "-f", "logs", "-params", *tiny],
        cwd=work, env=env, capture_output=True, text=True, timeout=600,
    )  # fmt: skip
    assert result.returncode == 0, result.stderr[-3000:]
    assert f"Loading hyperparameters from: {Path(target) / 'sb3_dbd' / 'zoo_configs' / 'dbd_cpu.yml'}" in result.stdout
    assert (work / "logs" / "dbd" / "Pendulum-v1_1" / "Pendulum-v1.zip").is_file()
