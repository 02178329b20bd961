import sys, time
sys.path.insert(0, "/work/main")
import jax, jax.numpy as jp
from mjx_stretch.env import CupPlacementEnv, EnvConfig
from mjx_stretch.rollout import make_rollout_fn
from mjx_stretch.scripted import ScriptedController
env = CupPlacementEnv(EnvConfig(episode_length=20))
ctl = ScriptedController(env)
fn = make_rollout_fn(env, lambda s, k: ctl.act(s), 8)
t0 = time.perf_counter(); lowered = jax.jit(fn).lower(jax.random.PRNGKey(0)); t1 = time.perf_counter()
c = lowered.compile(); t2 = time.perf_counter()
out = c(jax.random.PRNGKey(0)); jax.block_until_ready(out); t3 = time.perf_counter()
out = c(jax.random.PRNGKey(1)); jax.block_until_ready(out); t4 = time.perf_counter()
print(f"{sys.argv[1]}: lower {t1-t0:.1f} s, compile {t2-t1:.1f} s, run1 {t3-t2:.2f} s, run2 {t4-t3:.2f} s", flush=True)
