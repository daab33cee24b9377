"""Zoo training runs as a user starts them: the progress bars, resuming with -i, a silent Optuna server, and the
temporary files of killed saves."""

import contextlib
import io
import json
import re
import socket
import struct
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path

import pytest
import rich
import yaml
from rich.console import Console

from conftest import TINY_ALGO_KWARGS, TINY_POLICY_KWARGS
from sb3_dbd import DBD
from sb3_dbd import zoo
from sb3_dbd.callbacks import CheckpointWithBufferCallback
from sb3_dbd.zoo import main, storage_with_timeout

TINY_PENDULUM = {
    "policy": "MlpPolicy",
    "n_timesteps": 100,
    "batch_size": 4,
    "sequence_length": 8,
    "learning_starts": 50,
    "train_freq": 50,
    "gradient_steps": 3,
    "buffer_size": 2000,
    "imagination_horizon": 5,
    "policy_kwargs": f"dict({', '.join(f'{key}={value}' for key, value in TINY_POLICY_KWARGS.items())})",
}


def pendulum_config(path: Path, **extra) -> Path:
    path.write_text(yaml.safe_dump({"Pendulum-v1": {**TINY_PENDULUM, **extra}}))
    return path


def train(config: Path, logs: Path, *extra: str) -> None:
    command = ["train", "--algo", "dbd", "--env", "Pendulum-v1", "--conf-file", str(config), "-f", str(logs)]
    main([*command, "--seed", "0", "--num-threads", "1", "--eval-freq", "-1", *extra])


def dead_pid() -> int:
    process = subprocess.Popen([sys.executable, "-c", "pass"])
    process.wait()
    return process.pid


@pytest.fixture
def live_pid():
    """The pid of another process that is alive for the duration of the test."""
    process = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    yield process.pid
    process.kill()
    process.wait()


@pytest.fixture
def terminal(monkeypatch) -> io.StringIO:
    """What rich draws, as on a terminal (tqdm.rich bars draw on rich's global console)."""
    screen = io.StringIO()
    monkeypatch.setattr(rich, "_console", Console(file=screen, force_terminal=True, color_system=None, width=120))
    return screen


def test_zoo_progress_shows_the_env_step_bar_and_the_update_bar(tmp_path, terminal):
    train(pendulum_config(tmp_path / "tiny.yml"), tmp_path / "logs", "--progress")
    drawn = terminal.getvalue()
    assert "gradient steps" in drawn and "3/3" in drawn  # the bar over the update phase at step 100, to its end
    # The env-step bar, drawn up to date above the first drawing of the update bar (a line of its own).
    assert "100/100" in drawn.split("\ngradient steps")[0]
    # The project's env-step bar: time left at the average rate, "[ elapsed < left ]", without SB3's "it/s" rate.
    assert re.search(r"100/100 \[ \d+:\d\d:\d\d < \d+:\d\d:\d\d \]", drawn), drawn[-500:]
    assert "it/s" not in drawn


def test_resume_with_i_continues_the_count_without_a_second_warm_up(tmp_path, capsys, live_pid):
    config = pendulum_config(tmp_path / "tiny.yml", learning_starts=100)
    train(config, tmp_path / "logs", "--save-freq", "50", "--save-replay-buffer")
    first = tmp_path / "logs" / "dbd" / "Pendulum-v1_1"
    # Temporaries of saves killed in the first run: step-numbered names, never saved to again.
    stale = [first / f".rl_model_75_steps.zip.{dead_pid()}.tmp", first / f".replay_buffer.pkl.{dead_pid()}.tmp"]
    in_use = first / f".rl_model_75_steps.zip.{live_pid}.tmp"  # a live process is writing it
    for path in [*stale, in_use]:
        path.write_bytes(b"half a file")
    capsys.readouterr()

    train(config, tmp_path / "logs", "--save-freq", "50", "-i", str(first / "rl_model_100_steps.zip"), "-n", "100")
    out = capsys.readouterr().out
    second = tmp_path / "logs" / "dbd" / "Pendulum-v1_2"
    assert DBD.load(second / "Pendulum-v1.zip").num_timesteps == 200  # 100 loaded + 100 more
    # Updates right away (no learning_starts warm-up again) and checkpoints named by the total count.
    assert re.findall(r"Update phase at step ([\d,]+):", out) == ["150", "200"]
    assert sorted(path.name for path in second.glob("rl_model_*.zip")) == ["rl_model_150_steps.zip", "rl_model_200_steps.zip"]
    assert "Loading the checkpoint's replay buffer" in out
    assert not any(path.exists() for path in stale) and in_use.exists()
    names = ", ".join(sorted(path.name for path in stale))
    assert f"Removed 2 temporary files of killed saves in {first}: {names}" in out


def test_run_json_names_the_model_a_resumed_run_continues_from(tmp_path):
    config = pendulum_config(tmp_path / "tiny.yml", n_timesteps=50, learning_starts=1000)  # no update: quick runs
    train(config, tmp_path / "logs")
    first = tmp_path / "logs" / "dbd" / "Pendulum-v1_1"
    trained_agent = str(first / "Pendulum-v1.zip")
    train(config, tmp_path / "logs", "-i", trained_agent, "-n", "50")
    assert json.loads((first / "run.json").read_text())["trained_agent"] is None
    resumed = json.loads((tmp_path / "logs" / "dbd" / "Pendulum-v1_2" / "run.json").read_text())
    assert resumed["trained_agent"] == trained_agent and resumed["n_timesteps"] == 50


def test_a_resume_whose_buffer_does_not_fit_fails_in_one_line_and_leaves_no_run_folder(tmp_path, capsys):
    config = pendulum_config(tmp_path / "tiny.yml", n_timesteps=60, learning_starts=1000)  # no update: quick runs
    train(config, tmp_path / "logs", "--save-replay-buffer")
    first = tmp_path / "logs" / "dbd" / "Pendulum-v1_1"
    capsys.readouterr()
    with pytest.raises(SystemExit) as exit_info:
        train(config, tmp_path / "logs", "-i", str(first / "Pendulum-v1.zip"), "-n", "50", "-params", "n_envs:2")
    assert exit_info.value.code == 2
    error = capsys.readouterr().err.strip().splitlines()
    assert len(error) == 1 and error[0].startswith(f"dbd-train: error: -i {first / 'Pendulum-v1.zip'}: "), error
    assert sorted(path.name for path in (tmp_path / "logs" / "dbd").iterdir()) == ["Pendulum-v1_1"]


def test_a_run_that_fails_before_training_leaves_no_empty_numbered_folder(tmp_path, monkeypatch):
    config = pendulum_config(tmp_path / "tiny.yml", n_timesteps=60, learning_starts=1000)

    def broken(*args, **kwargs):
        raise RuntimeError("the env could not be made")

    monkeypatch.setattr(zoo.ExperimentManager, "create_envs", broken)
    with pytest.raises(RuntimeError, match="the env could not be made"):
        train(config, tmp_path / "logs")
    assert list((tmp_path / "logs" / "dbd").iterdir()) == []


def test_enjoy_from_a_folder_without_runs_fails_in_one_line(tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "logs").mkdir()
    for folder, why in (("no_such_folder", "does not exist"), ("logs", "has no dbd/ folder of runs")):
        with pytest.raises(SystemExit) as exit_info:
            main(["enjoy", "--algo", "dbd", "--env", "Pendulum-v1", "-f", folder, "--no-render", "-n", "10"])
        assert exit_info.value.code == 2
        error = capsys.readouterr().err.strip().splitlines()
        assert error == [
            f"dbd-enjoy: error: -f {folder!r} {why} (working directory: {tmp_path}): give the -f folder that "
            "`python -m sb3_dbd.zoo train --algo dbd ... -f <folder>` trained into (default: logs)"
        ]


def test_checkpoint_callback_removes_dead_saves_temporaries_when_it_starts(tmp_path, live_pid):
    dead = dead_pid()
    stale = [tmp_path / f".rl_model_425_steps.zip.{dead}.tmp", tmp_path / f".rl_model_replay_buffer_425_steps.pkl.{dead}.tmp"]
    kept = [
        tmp_path / f".rl_model_450_steps.zip.{live_pid}.tmp",  # being written by a live process
        tmp_path / f".other_425_steps.zip.{dead}.tmp",  # not a file of this callback's name_prefix
        tmp_path / f".rl_model_425_steps.zip.{dead}.part",  # not a temporary of a save
    ]
    for path in [*stale, *kept]:
        path.write_bytes(b"half a file")
    model = DBD("MlpPolicy", "Pendulum-v1", seed=0, **TINY_ALGO_KWARGS)
    model.learn(10, callback=CheckpointWithBufferCallback(1000, str(tmp_path), verbose=0))
    assert not any(path.exists() for path in stale)
    assert all(path.exists() for path in kept)


#: Seconds the silent server keeps its connections open: a client without a timeout then fails, not hangs.
SILENT_FOR = 30


@contextlib.contextmanager
def loopback_server(greet: Callable[[socket.socket], None]):
    """
    A server on 127.0.0.1 that accepts connections, passes each to ``greet`` and then never answers (for
    ``SILENT_FOR`` s, then it closes them); yields its port.
    """
    server = socket.socket()
    server.bind(("127.0.0.1", 0))
    server.listen()
    server.settimeout(0.1)
    stop, deadline, connections = threading.Event(), time.monotonic() + SILENT_FOR, []

    def accept() -> None:
        while not stop.is_set() and time.monotonic() < deadline:
            try:
                connection = server.accept()[0]
            except TimeoutError:
                continue
            connections.append(connection)
            greet(connection)
        for connection in connections:
            connection.close()
        server.close()

    thread = threading.Thread(target=accept, daemon=True)
    thread.start()
    try:
        yield server.getsockname()[1]
    finally:
        stop.set()
        thread.join()


@pytest.fixture
def silent_server():
    """A server on 127.0.0.1 that accepts connections and never answers; yields its port."""
    with loopback_server(lambda connection: None) as port:
        yield port


@pytest.mark.parametrize("mode", [["-optimize", "--n-trials", "1"], ["--trial-id", "1"]])
def test_a_storage_server_that_never_answers_fails_in_time_naming_the_url(tmp_path, capsys, monkeypatch, silent_server, mode):
    monkeypatch.setattr(zoo, "STORAGE_CONNECT_TIMEOUT", 2)  # the default wait, shortened
    url = f"postgresql+psycopg2://optuna:hunter2@127.0.0.1:{silent_server}/optuna"
    start = time.monotonic()
    with pytest.raises(SystemExit) as error:
        train(pendulum_config(tmp_path / "tiny.yml"), tmp_path / "logs", *mode, "--storage", url, "--study-name", "s")
    assert time.monotonic() - start < SILENT_FOR
    assert error.value.code == 2
    message = capsys.readouterr().err
    assert message.startswith(
        f"dbd-train: error: --storage postgresql+psycopg2://optuna:***@127.0.0.1:{silent_server}/optuna"
        "?connect_timeout=2: could not connect to the database (waiting at most connect_timeout=2 s): "
    )
    assert "timeout expired" in message and "hunter2" not in message


def _pg_message(kind: bytes, body: bytes) -> bytes:
    return kind + struct.pack("!i", len(body) + 4) + body


def _log_in(connection: socket.socket) -> None:
    """Answer a libpq login as PostgreSQL does (no TLS, any password): AuthenticationOk, the parameters libpq
    expects, ReadyForQuery."""
    while True:
        length, code = struct.unpack("!ii", connection.recv(8))
        if code in (80877103, 80877104):  # SSLRequest, GSSENCRequest: refused, go on in plain text
            connection.sendall(b"N")
            continue
        connection.recv(length - 8)  # the rest of the StartupMessage
        break
    answer = _pg_message(b"R", struct.pack("!i", 0))
    for key, value in [("server_version", "15.0"), ("client_encoding", "UTF8"), ("DateStyle", "ISO, MDY"),
                       ("integer_datetimes", "on"), ("standard_conforming_strings", "on")]:  # fmt: skip
        answer += _pg_message(b"S", f"{key}\0{value}\0".encode())
    connection.sendall(answer + _pg_message(b"K", struct.pack("!ii", 1, 2)) + _pg_message(b"Z", b"I"))


@pytest.fixture
def stalling_server():
    """A PostgreSQL stand-in on 127.0.0.1 that completes every login and then never answers a query; yields its port."""
    import psycopg2.extensions

    with loopback_server(_log_in) as port:
        yield port
    psycopg2.extensions.set_wait_callback(None)  # the runs installed theirs in this process


def test_every_round_trip_to_a_storage_that_stalls_after_login_is_bounded(stalling_server, monkeypatch):
    import psycopg2

    monkeypatch.setattr(zoo, "STORAGE_ANSWER_TIMEOUT", 1)
    zoo.bound_storage_round_trips(f"postgresql+psycopg2://optuna:hunter2@127.0.0.1:{stalling_server}/optuna")
    connection = psycopg2.connect(host="127.0.0.1", port=stalling_server, user="optuna", password="hunter2", dbname="optuna")
    start = time.monotonic()
    with pytest.raises(zoo.storage_no_answer(), match=r"accepted the connection but did not answer within 1 s") as error:
        connection.cursor().execute("SELECT 1")  # logged in: the query waits for an answer that never comes
    assert time.monotonic() - start < 5
    assert f"postgresql+psycopg2://optuna:***@127.0.0.1:{stalling_server}/optuna" in str(error.value)
    assert "hunter2" not in str(error.value)


@pytest.mark.parametrize("mode", [["-optimize", "--n-trials", "1"], ["--trial-id", "1"]])
def test_a_storage_that_logs_in_and_stalls_fails_the_run_in_time_naming_the_server(
    tmp_path, capsys, monkeypatch, stalling_server, mode
):
    monkeypatch.setattr(zoo, "STORAGE_ANSWER_TIMEOUT", 2)
    url = f"postgresql+psycopg2://optuna:hunter2@127.0.0.1:{stalling_server}/optuna"
    start = time.monotonic()
    with pytest.raises(SystemExit) as error:
        train(pendulum_config(tmp_path / "tiny.yml"), tmp_path / "logs", *mode, "--storage", url, "--study-name", "s")
    assert time.monotonic() - start < SILENT_FOR and error.value.code == 2
    message = capsys.readouterr().err
    server = f"postgresql+psycopg2://optuna:***@127.0.0.1:{stalling_server}/optuna?connect_timeout=10"
    assert message.startswith(f"dbd-train: error: --storage {server}: the database server at {server} accepted the")
    assert "did not answer within 2 s" in message and "hunter2" not in message
    assert list((tmp_path / "logs").rglob("run.json")) == []


def test_storage_urls_get_a_connect_timeout_unless_they_set_one():
    assert storage_with_timeout("postgresql+psycopg2://u:p%40ss@db:5432/optuna") == (
        "postgresql+psycopg2://u:p%40ss@db:5432/optuna?connect_timeout=10"
    )
    assert (
        storage_with_timeout("mysql+pymysql://u:p@db/optuna", timeout=3) == "mysql+pymysql://u:p@db/optuna?connect_timeout=3"
    )
    kept = "postgresql+psycopg2://u:p@db/optuna?connect_timeout=60"
    assert storage_with_timeout(kept) == kept
    for url in ("sqlite:///study.db", "logs/study.log"):  # no server to wait for
        assert storage_with_timeout(url) == url
