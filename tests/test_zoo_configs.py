"""Every zoo block of an sb3_dbd env does Dreamer v1's updates per frame, and every DBD and hybrid block trains its prior."""

import inspect
import pathlib
import re

import pytest
import yaml

import sb3_dbd  # noqa: F401  (registers the sb3_dbd/... env ids)
from sb3_dbd import DBD
from sb3_dbd.envs import ENV_IDS
from sb3_dbd.trained_env import env_action_repeat

CONFIGS = sorted((pathlib.Path(__file__).parent.parent / "zoo_configs").glob("*.yml"))
#: Dreamer v1 (danijar/dreamer define_config): 100 updates every 1,000 frames.
DREAMER_UPDATES_PER_1000_FRAMES = 100.0


def env_blocks(path: pathlib.Path) -> dict[str, dict]:
    return {env_id: block for env_id, block in yaml.safe_load(path.read_text()).items() if env_id.startswith("sb3_dbd/")}


def action_repeat(env_id: str, block: dict) -> int:
    """The block's ``env_kwargs`` action repeat, else the registered env's default."""
    repeat = env_action_repeat(env_id, block.get("env_kwargs"))
    assert repeat is not None, f"{env_id} has no action_repeat"
    return repeat


def updates_per_1000_frames(env_id: str, block: dict) -> float:
    return 1000.0 * block["gradient_steps"] / (block["train_freq"] * action_repeat(env_id, block))


def block_text(path: pathlib.Path, env_id: str) -> str:
    """The lines of ``env_id``'s block, with those of the blocks it merges (YAML anchors), comments included."""
    text = path.read_text()
    starts = {match.group(1): match.start() for match in re.finditer(r"^(\S[^:\n]*):", text, flags=re.MULTILINE)}
    ordered = sorted(starts.values())

    def lines_of(key: str) -> str:
        start = starts[key]
        following = [position for position in ordered if position > start]
        return text[start : following[0] if following else len(text)]

    own = lines_of(env_id)
    anchors = {match.group(1): key for key in starts for match in re.finditer(r"&([\w-]+)", lines_of(key).split("\n")[0])}
    merged = [lines_of(anchors[name]) for name in re.findall(r"<<: \*([\w-]+)", own)]
    return own + "".join(merged)


@pytest.mark.parametrize("path", CONFIGS, ids=lambda path: path.name)
def test_every_block_does_dreamers_updates_per_frame_or_says_why_not(path):
    blocks = env_blocks(path)
    assert blocks, path
    for env_id, block in blocks.items():
        ratio = updates_per_1000_frames(env_id, block)
        if ratio == pytest.approx(DREAMER_UPDATES_PER_1000_FRAMES):
            continue
        stated = f"{ratio:g} updates per 1,000 frames (Dreamer v1: 100)"
        assert stated in block_text(path, env_id), (
            f"{path.name}: {env_id} does {ratio:g} updates per 1,000 frames at action repeat "
            f"{action_repeat(env_id, block)}; a block that does fewer than Dreamer v1's 100 says so in a comment: "
            f"'# {stated}, <why>'"
        )


def test_every_block_does_dreamers_updates_per_frame():
    fewer = {
        (path.name, env_id)
        for path in CONFIGS
        for env_id, block in env_blocks(path).items()
        if updates_per_1000_frames(env_id, block) != pytest.approx(DREAMER_UPDATES_PER_1000_FRAMES)
    }
    assert fewer == set()


def test_every_cpu_pixel_block_is_the_pixel_world_model_studys_setting():
    """Every pixel id of the CPU configs, swing-up and balance alike, on the setting the study chose."""
    chosen = {"image_shift": 4, "batch_size": 16, "sequence_length": 16, "kl_free_nats": 0.0, "kl_balance": 0.8}
    auxiliary = {"self_prediction": {"horizon": 5, "coef": 10.0}, "return_prediction": {"horizon": 8}}
    for name, decoder, bisim in (("dbd_cpu.yml", 0.0, 0.5), ("dreamer_cpu.yml", 1.0, 0.0), ("hybrid_cpu.yml", 1.0, 0.5)):
        blocks = {
            env_id: block for env_id, block in env_blocks(CONFIGS[0].parent / name).items() if block["policy"] == "CnnPolicy"
        }
        assert set(ENV_IDS) <= set(blocks), name
        for env_id, block in blocks.items():
            assert {key: block[key] for key in chosen} == chosen, (name, env_id)
            assert block["env_kwargs"] == {"action_repeat": 8} and block["n_timesteps"] == 12_500, (name, env_id)
            assert block["reconstruction_coef"] == decoder and block["bisim_coef"] == bisim, (name, env_id)
            assert block.get("auxiliary_losses") == (None if name == "dreamer_cpu.yml" else auxiliary), (name, env_id)
            assert "cnn_depth=8" in block["policy_kwargs"] and "deter_size=64" in block["policy_kwargs"], (name, env_id)
            # The actor and critic at DBD's defaults (Dreamer v1's), as the state blocks have them.
            assert not {"actor_learning_rate", "critic_learning_rate", "symlog_values", "tau"} & set(block), (name, env_id)


def test_block_text_finds_a_merged_blocks_comment(tmp_path):
    path = tmp_path / "config.yml"
    path.write_text("a/x: &shared\n  n: 1  # the shared comment\n\na/y:\n  <<: *shared\n  m: 2\n\nb/z:\n  n: 3\n")
    assert "the shared comment" in block_text(path, "a/y") and "m: 2" in block_text(path, "a/y")
    assert "the shared comment" not in block_text(path, "b/z")


def test_ratio_reads_the_blocks_action_repeat_and_the_envs_default():
    env_id = "sb3_dbd/cartpole-swingup-video-train-v0"
    assert action_repeat(env_id, {}) == 2
    assert updates_per_1000_frames(env_id, {"train_freq": 500, "gradient_steps": 100}) == 100.0
    block = {"train_freq": 125, "gradient_steps": 100, "env_kwargs": {"action_repeat": 8}}
    assert updates_per_1000_frames(env_id, block) == 100.0
    assert updates_per_1000_frames(env_id, {**block, "gradient_steps": 25}) == 25.0


@pytest.mark.parametrize("path", [path for path in CONFIGS if not path.name.startswith("dreamer")], ids=lambda p: p.name)
def test_every_dbd_and_hybrid_block_has_no_kl_floor(path):
    """Without free nats the KL always passes gradient to the prior (kl_balance of it), whatever the KL's size."""
    default = inspect.signature(DBD).parameters["kl_free_nats"].default
    for env_id, block in yaml.safe_load(path.read_text()).items():
        assert block.get("kl_free_nats", default) == 0.0, (path.name, env_id)
        assert block.get("kl_balance", inspect.signature(DBD).parameters["kl_balance"].default) > 0.0, (path.name, env_id)
