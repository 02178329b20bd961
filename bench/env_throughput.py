"""Control steps/s of reset + step of the cup env against batch size.

    python -m bench.env_throughput --batches=64,256 --steps=50 [--rewards=hand,learned]
        [--scripted_episodes=1000] [--out=bench.json]

Random actions in [-1, 1]; one compiled function per batch size (``jit(vmap(reset
then lax.scan(step)))``); timed on the second call so compilation is reported apart.
``--rewards=learned`` runs the same env with a (randomly initialised) learned
preference reward fused into the step, to price the fusion against the hand-coded
reward in the same run; ``learned_discounted``, ``learned_inputs`` (every input
group) and ``learned_segment`` are the reward model's options (``LEARNED``). For each
learned reward the reward function alone is timed too (``jit(vmap)`` over a batch of
contexts), as a share of the hand-coded env's step.  ``--scripted_episodes=N`` also
reports the scripted controller's success rate over N randomised episodes.
"""

from __future__ import annotations

import sys
import time

import jax
import numpy as np

from common import io
from mjx_stretch.env import CupPlacementEnv, EnvConfig

# Learned rewards by name: RewardModelConfig overrides (the default model, and options).
LEARNED: dict[str, dict] = {
    "learned": {},
    "learned_discounted": {"aggregation": "discounted"},
    "learned_inputs": {"inputs": ("obs", "action", "dobs", "prev_action", "daction",
                                  "progress", "last", "start", "jerk")},
    "learned_segment": {"architecture": "segment"},
}


def make_env(reward: str, config: EnvConfig) -> CupPlacementEnv:
    if reward == "hand":
        return CupPlacementEnv(config)
    if reward in LEARNED:
        from mjx_stretch.env import OBS_SIZE
        from mjx_stretch.rewards import HandCodedReward
        from models.reward_model import LearnedReward, RewardModelConfig

        learned = LearnedReward(RewardModelConfig(**LEARNED[reward]), obs_size=OBS_SIZE,
                                hand=HandCodedReward(config.reward), hand_weight=0.0,
                                learned_weight=1.0)
        return CupPlacementEnv(config, reward_fn=learned, reward_params=learned.init_params())
    raise SystemExit(f"unknown reward {reward!r} (hand, {', '.join(LEARNED)})")


def time_reward_fn(env: CupPlacementEnv, batch: int, repeats: int = 20) -> float:
    """Seconds per call of the env's reward function alone on ``batch`` contexts."""
    from mjx_stretch.rewards import RewardContext, context_shapes

    shapes = context_shapes(env.observation_size, env.action_size)
    keys = jax.random.split(jax.random.PRNGKey(0), len(shapes))
    ctx = RewardContext(**{k: jax.random.normal(key, (batch, *s)) for key, (k, s) in
                           zip(keys, shapes.items(), strict=True)})
    fn = jax.jit(jax.vmap(lambda c: env.reward_fn(env.reward_params, c)[0]))
    fn(ctx).block_until_ready()
    t0 = time.perf_counter()
    for _ in range(repeats):
        out = fn(ctx)
    out.block_until_ready()
    return (time.perf_counter() - t0) / repeats


def time_batch(env: CupPlacementEnv, batch: int, steps: int, seed: int = 0) -> dict:
    def run(rng: jax.Array) -> jax.Array:
        k_reset, k_act = jax.random.split(rng)
        states = jax.vmap(env.reset)(jax.random.split(k_reset, batch))

        def body(s, k):
            a = jax.random.uniform(k, (batch, env.action_size), minval=-1.0, maxval=1.0)
            s = jax.vmap(env.step)(s, a)
            return s, s.reward.mean()

        _, r = jax.lax.scan(body, states, jax.random.split(k_act, steps))
        return r.mean()

    fn = jax.jit(run)
    t0 = time.perf_counter()
    fn(jax.random.PRNGKey(seed)).block_until_ready()
    compile_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    out = fn(jax.random.PRNGKey(seed + 1)).block_until_ready()
    run_s = time.perf_counter() - t0
    if not np.isfinite(float(out)):
        raise RuntimeError(f"non-finite reward at batch {batch}")
    sps = batch * steps / run_s
    return {"batch": batch, "steps": steps, "compile_s": compile_s, "run_s": run_s,
            "control_steps_per_s": sps,
            "physics_steps_per_s": sps * env.config.n_substeps}


def scripted_success(config: EnvConfig, n: int, seed: int = 0) -> dict:
    from mjx_stretch.rollout import make_rollout_fn
    from mjx_stretch.scripted import ScriptedController

    env = CupPlacementEnv(config)
    ctl = ScriptedController(env)
    traj = make_rollout_fn(env, lambda s, k: ctl.act(s), n)(jax.random.PRNGKey(seed))
    success = np.asarray(traj["metrics/success"][:, -1])
    from common.stats import wilson_interval

    k, p = int(success.sum()), float(success.mean())
    return {"episodes": n, "successes": k, "success_rate": p,
            "ci95": list(wilson_interval(k, n)),
            "mean_steps_to_success": float(np.argmax(
                np.asarray(traj["metrics/success"]) > 0, axis=1)[success > 0].mean())}


def main(argv: list[str] | None = None) -> dict:
    from common.cli import override, split_argv

    values, rest = split_argv(sys.argv[1:] if argv is None else argv)
    if rest:
        raise SystemExit(f"unexpected arguments: {rest}")
    batches = [int(b) for b in values.pop("batches", "16,64").split(",")]
    if any(b <= 0 for b in batches):
        raise SystemExit(f"--batches must be positive integers, got {batches}")
    steps = int(values.pop("steps", "50"))
    rewards = values.pop("rewards", "hand").split(",")
    scripted_n = int(values.pop("scripted_episodes", "0"))
    out_path = values.pop("out", None)
    config = override(EnvConfig(), {k.removeprefix("env."): v for k, v in values.items()})
    device = jax.devices()[0]
    print(f"device: {device.device_kind} ({jax.default_backend()}), jax {jax.__version__}, "
          f"{config.n_substeps} substeps of {config.physics_dt * 1e3:.0f} ms per control step")
    rows: list[dict] = []
    result = {"device": device.device_kind, "backend": jax.default_backend(), "rows": rows}
    print("| reward | batch | compile s | control steps/s | physics steps/s |")
    print("|---|---|---|---|---|")
    for reward in rewards:
        env = make_env(reward, config)
        for b in batches:
            row = {"reward": reward, **time_batch(env, b, steps)}
            if reward != "hand":
                row["reward_fn_s"] = time_reward_fn(env, b)
            rows.append(row)
            print(f"| {reward} | {b:,} | {row['compile_s']:.1f} | "
                  f"{row['control_steps_per_s']:,.0f} | {row['physics_steps_per_s']:,.0f} |",
                  flush=True)
            if out_path:  # row by row: a run stopped at its time limit keeps its rows
                io.write_json(out_path, result)
    if len(rewards) > 1:
        base = {r["batch"]: r["control_steps_per_s"] for r in rows if r["reward"] == rewards[0]}
        for r in rows:
            if r["reward"] != rewards[0]:
                slow = base[r["batch"]] / r["control_steps_per_s"] - 1
                alone = r["reward_fn_s"] * base[r["batch"]] / r["batch"]
                print(f"{r['reward']} vs {rewards[0]} at batch {r['batch']:,}: "
                      f"{slow:+.1%} time per step; the reward function alone "
                      f"{alone:.1%} of the {rewards[0]} step")
    if scripted_n:
        result["scripted"] = scripted_success(config, scripted_n)
        s = result["scripted"]
        print(f"scripted controller: {s['successes']}/{s['episodes']} = {s['success_rate']:.1%} "
              f"(95% CI {s['ci95'][0]:.1%}-{s['ci95'][1]:.1%}), "
              f"mean {s['mean_steps_to_success']:.1f} steps to success")
    if out_path:
        io.write_json(out_path, result)
    return result


if __name__ == "__main__":
    from common.process import set_defaults

    set_defaults()  # before any JAX computation
    main()
