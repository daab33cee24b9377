#!/usr/bin/env bash
# The GPU figures of docs/benchmarks.md in one command (at most 8 minutes: the time limits of the measurements add up
# to 475 s), on a machine with a CUDA build of torch. One JSON, OUT/gpu_checks.json, holds every figure:
#
# - updates/s of DBD's update at Dreamer-v1 size (batch 50 x 50, horizon 15, 64x64x3): eager float32, eager
#   bfloat16, compiled bfloat16 (sb3_dbd.compiled_update.compile_update) and graphed bfloat16 (the same with
#   mode="reduce-overhead": CUDA graphs); the goal is >= 40 updates/s;
# - milliseconds per B50 x L50 replay sample onto the GPU: through pinned memory, copied asynchronously (the
#   buffer's path), against a pageable copy;
# - agent steps/s of the distracted pixel env (cartpole swingup, video distractors, action repeat 2);
# - a 2-minute DBD learn() on sb3_dbd/cartpole-swingup-video-train-v0 with the fastest update that ran, as env
#   frames/s end to end (the goal, 1M frames in an hour, is 278 frames/s).
#
# Each measurement runs in its own process under a time limit; one that fails or runs out of time is recorded in
# the JSON with its error and the others still run. Logs: OUT/*.log.
#
# Usage: bash scripts/gpu_checks.sh [OUT_DIR]     (default runs/gpu)
set -euo pipefail
if [[ "${1:-}" == "-h" || "${1:-}" == "--help" ]]; then
    sed -n '2,17p' "$0" | sed 's/^# \{0,1\}//'
    exit 0
fi
out=${1:-runs/gpu}
mkdir -p "$out"
export PYTHONUNBUFFERED=1
export MUJOCO_GL=${MUJOCO_GL:-egl}
export PYTHONPATH="$(cd "$(dirname "$0")/.." && pwd)${PYTHONPATH:+:$PYTHONPATH}"
learn_seconds=${GPU_CHECKS_LEARN_SECONDS:-120}

python - <<'PY' 2>&1 | tee "$out/device.txt"
import torch

if not torch.cuda.is_available():
    raise SystemExit("scripts/gpu_checks.sh needs a CUDA device, and torch.cuda.is_available() is False")
print(f"torch {torch.__version__}, {torch.cuda.get_device_name(0)}")
PY

# measure NAME SECONDS ARGS...: run one measurement of the Python below; it writes OUT/NAME.json.
measure() {
    local name=$1 seconds=$2
    shift 2
    if ! timeout --kill-after=10 "$seconds" python - "$out/$name.json" "$@" >"$out/$name.log" 2>&1 <<'PY'; then
import json
import sys
import time

import numpy as np
import torch as th

sys.path.insert(0, "scripts")
path, kind, *args = sys.argv[1:]
th.backends.cudnn.benchmark = True
result = {}
if kind == "updates":
    from benchmark_train import SIZES, filled_model
    from sb3_dbd import DBD
    from sb3_dbd.compiled_update import compile_update

    precision, compile_mode, steps = args[0], args[1], int(args[2])
    model = filled_model(DBD, SIZES["dreamer-v1"], "cuda", precision=precision)
    if compile_mode != "eager":
        compile_update(model, mode=None if compile_mode == "default" else compile_mode)
    batch_size = model.batch_size
    start = time.perf_counter()
    for _ in range(3):  # compiles, records the CUDA graphs
        model._gradient_step(model.replay_buffer.sample(batch_size))
    th.cuda.synchronize()
    result["first_3_s"] = time.perf_counter() - start
    start = time.perf_counter()
    for _ in range(steps):  # sampling included: what train() does
        model._gradient_step(model.replay_buffer.sample(batch_size))
    th.cuda.synchronize()
    seconds = time.perf_counter() - start
    batches = [model.replay_buffer.sample(batch_size) for _ in range(steps)]
    th.cuda.synchronize()
    start = time.perf_counter()
    for batch in batches:
        model._gradient_step(batch)
    th.cuda.synchronize()
    result.update(
        updates_per_s=steps / seconds,
        updates_per_s_without_sampling=steps / (time.perf_counter() - start),
        steps=steps,
        precision=precision,
        compile=compile_mode,
        shape="B50xL50 H15, 64x64x3, deter 200, stoch 30, width 400, depth 32",
        peak_memory_gib=th.cuda.max_memory_allocated() / 2**30,
    )
elif kind == "sampling":
    from benchmark_train import SIZES, filled_model
    from sb3_dbd import DBD
    from sb3_dbd.buffers import STORAGE, gather_windows

    buffer = filled_model(DBD, SIZES["dreamer-v1"], "cuda").replay_buffer
    rounds = int(args[0])

    def pageable() -> list:  # numpy gather, then th.as_tensor(..., device): a synchronous pageable copy
        indices = buffer.window_indices(50)
        return [th.as_tensor(gather_windows(getattr(buffer, name), *indices), device="cuda") for name in STORAGE]

    def pinned() -> list:  # the buffer's sample: gathered into pinned memory, copied asynchronously
        return list(buffer.sample(50))

    state = np.random.get_state()
    reference = pageable()
    np.random.set_state(state)
    result["values_equal"] = all(
        th.equal(a.float(), b.float()) for a, b in zip(reference, pinned(), strict=True)
    )
    for name, sample in (("pageable", pageable), ("pinned", pinned)) * 2:  # taking turns, the second pair counts
        th.cuda.synchronize()
        start = time.perf_counter()
        for _ in range(rounds):
            sample()
        th.cuda.synchronize()
        result[f"{name}_ms_per_sample"] = 1e3 * (time.perf_counter() - start) / rounds
    result["shape"] = "B50xL50, 64x64x3 uint8 observations"
elif kind == "env":
    import gymnasium as gym

    import sb3_dbd.envs  # noqa: F401  (registers the ids)

    env = gym.make("sb3_dbd/cartpole-swingup-video-train-v0")
    env.reset(seed=0)
    rng = np.random.default_rng(0)
    for _ in range(20):
        env.step(rng.uniform(-1, 1, env.action_space.shape).astype(np.float32))
    steps, start = 0, time.perf_counter()
    while time.perf_counter() - start < float(args[0]):
        _, _, terminated, truncated, _ = env.step(rng.uniform(-1, 1, env.action_space.shape).astype(np.float32))
        steps += 1
        if terminated or truncated:
            env.reset()
    result.update(agent_steps_per_s=steps / (time.perf_counter() - start), env="sb3_dbd/cartpole-swingup-video-train-v0")
elif kind == "learn":
    from stable_baselines3.common.callbacks import BaseCallback

    from sb3_dbd import DBD
    from sb3_dbd.compiled_update import compile_update

    precision, compile_mode, seconds = args[0], args[1], float(args[2])

    class StopAfter(BaseCallback):
        def _on_training_start(self) -> None:
            self.start = time.perf_counter()

        def _on_step(self) -> bool:
            return time.perf_counter() - self.start < seconds

    env_id = "sb3_dbd/cartpole-swingup-video-train-v0"
    model = DBD("CnnPolicy", env_id, buffer_size=100_000, precision=precision, device="cuda", seed=0)
    if compile_mode != "eager":
        compile_update(model, mode=None if compile_mode == "default" else compile_mode)
    callback = StopAfter()
    start = time.perf_counter()
    model.learn(10_000_000, callback=callback)
    wall = time.perf_counter() - start
    action_repeat = 2  # the registered pixel envs
    result.update(
        frames_per_s=model.num_timesteps * action_repeat / wall,
        agent_steps=model.num_timesteps,
        updates=model._n_updates,
        wall_s=wall,
        precision=precision,
        compile=compile_mode,
        note="learning_starts=2500 agent steps of prefill, then 100 updates every 500 agent steps (DBD's defaults)",
    )
result["device"] = th.cuda.get_device_name(0)
result["torch"] = th.__version__
with open(path, "w") as file:
    json.dump(result, file, indent=2)
print(json.dumps(result, indent=2))
PY
        echo "{\"error\": \"failed or ran past ${seconds}s: see $name.log\"}" >"$out/$name.json"
    fi
    cat "$out/$name.json"
}

measure updates_eager_float32 40 updates float32 eager 10
measure updates_eager_bfloat16 40 updates bfloat16 eager 20
measure updates_compiled_bfloat16 90 updates bfloat16 default 40
measure updates_graphed_bfloat16 90 updates bfloat16 reduce-overhead 40
measure sampling 20 sampling 50
measure env_steps 25 env 12

# The learning run with the fastest update that ran.
best=$(python - "$out" <<'PY'
import json
import sys
from pathlib import Path

rates = {}
for name in ("eager_bfloat16", "compiled_bfloat16", "graphed_bfloat16"):
    figures = json.loads((Path(sys.argv[1]) / f"updates_{name}.json").read_text())
    if "updates_per_s" in figures:
        rates[name] = figures["updates_per_s"]
mode = {"eager_bfloat16": "eager", "compiled_bfloat16": "default", "graphed_bfloat16": "reduce-overhead"}
print(mode[max(rates, key=rates.get)] if rates else "eager")
PY
)
measure learn "$((learn_seconds + 50))" learn bfloat16 "$best" "$learn_seconds"

python - "$out" <<'PY'
import json
import sys
from pathlib import Path

out = Path(sys.argv[1])
names = ["updates_eager_float32", "updates_eager_bfloat16", "updates_compiled_bfloat16", "updates_graphed_bfloat16",
         "sampling", "env_steps", "learn"]
figures = {name: json.loads((out / f"{name}.json").read_text()) for name in names}
figures["device"] = (out / "device.txt").read_text().strip()
(out / "gpu_checks.json").write_text(json.dumps(figures, indent=2))
for name in names:
    (out / f"{name}.json").unlink()  # merged into the one JSON
print(f"wrote {out / 'gpu_checks.json'}")
PY
