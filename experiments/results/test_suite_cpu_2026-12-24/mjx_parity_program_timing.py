"""The hopper parity program of tests/test_envs.py (4 x 400 MJX steps, vmapped scan): seconds to
lower, compile and run it once, at the XLA_FLAGS of the environment. Run from the repository root:
JAX_PLATFORMS=cpu XLA_FLAGS=--xla_backend_optimization_level=N python <this file>."""
import time, sys, os
sys.path.insert(0, '.')
import numpy as np, jax, jax.numpy as jnp
from tests import test_envs as T
from adaptive_q.envs import mjx_env
name='hopper'
env = mjx_env.MJXEnv(name, *T.PARITY_SOLVER[name])
rng=np.random.default_rng(1); A=env.spec.act_dim
acts=np.stack([rng.uniform(-1,1,(T.PARITY_STEPS,A))]*4).astype(np.float32)
qp=np.tile(env.mj_model.qpos0,(4,T.PARITY_STEPS,1)).astype(np.float32); qv=np.zeros((4,T.PARITY_STEPS,env.mj_model.nv),np.float32)
rs=np.array([False,True]*2)
def one(actions, ref_qpos, ref_qvel, resync):
    def body(state, x):
      action, qpos, qvel = x
      data = state.data
      data = data.replace(qpos=jnp.where(resync, qpos, data.qpos), qvel=jnp.where(resync, qvel, data.qvel))
      state = env.step(state.replace(data=data), action)
      return state, (state.obs, state.reward)
    state = env.reset_to(ref_qpos[0], ref_qvel[0])
    return jax.lax.scan(body, state, (actions, ref_qpos, ref_qvel))[1]
f=jax.jit(jax.vmap(one))
t=time.time(); lo=f.lower(acts,qp,qv,rs); t1=time.time(); c=lo.compile(); t2=time.time()
out=c(acts,qp,qv,rs); jax.block_until_ready(out); t3=time.time()
print(repr(os.environ.get("XLA_FLAGS", "")), f"lower {t1-t:.1f} compile {t2-t1:.1f} run {t3-t2:.1f}")
