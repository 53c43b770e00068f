#!/usr/bin/env bash
# Env transitions/s of LiftVec (ppo_eyesight.py's batched lift env) vs raw MuJoCo physics steps/s of the same model,
# with the same environments, threads and controls, measured side by side in alternating rounds (the machine is
# shared and noisy). ratio = (env transitions/s x physics steps per transition) / raw physics steps/s; goal >= 0.8.
# Wall-clock ratios: median over rounds; cpu_ratio: the same from process CPU time (all threads), which the other
# users of the machine disturb much less.
#   sweeps/bench_env.sh [NUM_ENVS] [NTHREAD] [ROUNDS]
# Last line: one JSON object, also written to runs/bench_env/result.json.
set -euo pipefail
cd "$(dirname "$0")/.."
[ -f .venv/bin/activate ] && . .venv/bin/activate
NUM_ENVS="${1:-16}" NTHREAD="${2:-2}" ROUNDS="${3:-12}" python - <<'PY'
import json, os, pathlib, time

import mujoco
import numpy as np
from mujoco import rollout

import ppo_eyesight as pe

n, nthread, rounds = int(os.environ["NUM_ENVS"]), int(os.environ["NTHREAD"]), int(os.environ["ROUNDS"])
episodes = 2  # different episodes, alternated: round r runs episode r % 2 on each side, raw then env
out = {"num_envs": n, "nthread": nthread, "rounds": rounds, "presets": {}}
for preset in pe.PRESETS:
    env = pe.LiftVec(num_envs=n, preset=preset, nthread=nthread, seed=0)
    m, sub = env.env_model[0], env.substeps
    rng = np.random.default_rng(0)
    actions = rng.normal(0, 1, (episodes * pe.EPISODE_STEPS, n, 12))
    # raw side: the same initial states and the ctrl the env would send, each held for `sub` physics steps,
    # one rollout call per episode (pure C stepping on the same thread pool size)
    ctrls = np.zeros((episodes, n, pe.EPISODE_STEPS * sub, m.nu))
    for e in range(episodes):
        env.reset(seed=e)
        for t in range(pe.EPISODE_STEPS):
            env.cmd = env.command(actions[e * pe.EPISODE_STEPS + t])
            ctrls[e, :, t * sub:(t + 1) * sub][..., pe.CONTROLLED] = env.cmd[:, None]
    pool = rollout.Rollout(nthread=nthread if nthread > 1 else 0)
    datas = [mujoco.MjData(m) for _ in range(max(1, nthread))]
    raw_rates, env_rates, raw_cpu, env_cpu = [], [], [], []
    inits = []
    for e in range(episodes):
        env.reset(seed=e)
        inits.append(env.state.copy())
    for r in range(rounds):
        e = r % episodes
        t0, c0 = time.perf_counter(), time.process_time()
        pool.rollout(m, datas, inits[e], ctrls[e], control_spec=mujoco.mjtState.mjSTATE_CTRL.value, chunk_size=env.chunk)
        raw_rates.append(pe.EPISODE_STEPS * sub * n / (time.perf_counter() - t0))
        raw_cpu.append(pe.EPISODE_STEPS * sub * n / (time.process_time() - c0))
        env.reset(seed=e)
        t0, c0 = time.perf_counter(), time.process_time()
        for a in actions[e * pe.EPISODE_STEPS:(e + 1) * pe.EPISODE_STEPS]:
            env.step(a)
        env_rates.append(pe.EPISODE_STEPS * n / (time.perf_counter() - t0))
        env_cpu.append(pe.EPISODE_STEPS * n / (time.process_time() - c0))
    pool.close()
    env.close()
    ratios = [e * sub / r for e, r in zip(env_rates, raw_rates, strict=True)]
    cpu_ratio = float(np.median(env_cpu)) * sub / float(np.median(raw_cpu))
    out["presets"][preset] = dict(substeps=sub, timestep=m.opt.timestep,
                                  env_transitions_per_s=float(np.median(env_rates)),
                                  env_physics_steps_per_s=float(np.median(env_rates)) * sub,
                                  raw_physics_steps_per_s=float(np.median(raw_rates)),
                                  ratio=float(np.median(ratios)), ratios=[round(r, 3) for r in ratios],
                                  cpu_ratio=cpu_ratio, env_transitions_per_cpu_s=float(np.median(env_cpu)),
                                  raw_physics_steps_per_cpu_s=float(np.median(raw_cpu)))
    print(f"{preset:6s}: env {np.median(env_rates):9.0f} transitions/s = {np.median(env_rates) * sub:9.0f} physics "
          f"steps/s | raw {np.median(raw_rates):9.0f} physics steps/s | ratio {np.median(ratios):.3f} "
          f"(per CPU-second: {cpu_ratio:.3f})", flush=True)
out["ratio"] = min(p["ratio"] for p in out["presets"].values())
out["env_transitions_per_s"] = out["presets"]["fast"]["env_transitions_per_s"]
run_dir = pathlib.Path("runs/bench_env")
run_dir.mkdir(parents=True, exist_ok=True)
(run_dir / "result.json").write_text(json.dumps(out, indent=1, sort_keys=True))
print(json.dumps(out, sort_keys=True))
PY
