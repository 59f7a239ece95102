"""Why tests/test_env_pool.py::test_workers_exit_when_the_parent_is_interrupted hung (issue 26):
a process started as a background job of a non-interactive shell (`cmd &`) has SIGINT ignored,
and a Python child keeps an ignored SIGINT, so the old PARENT never saw the Ctrl-C. Runs the old
and the new PARENT from this process; run from the repository root, in the foreground and as
`bash -c "python <this file> & wait"`."""
import os, signal, subprocess, sys, time
OLD = """
import tempfile, time
scratch = tempfile.TemporaryDirectory()
from adaptive_q.envs.gymnasium_backend import GymnasiumBackend
backend = GymnasiumBackend("hopper", num_workers=2)
backend.init_collectors(2, 0)
print(*[p.pid for p in backend._pool.procs], flush=True)
time.sleep(600)
"""
sys.path.insert(0, ".")
from tests.test_env_pool import PARENT as NEW
env = {**os.environ, "PYTHONPATH": ".", "JAX_PLATFORMS": "cpu"}
print("this process: SIGINT", int(signal.getsignal(signal.SIGINT)) if isinstance(signal.getsignal(signal.SIGINT), int) else signal.getsignal(signal.SIGINT))
for name, src in (("old", OLD), ("new", NEW)):
  p = subprocess.Popen([sys.executable, "-c", src], env=env, text=True, stdout=subprocess.PIPE, stderr=subprocess.PIPE, start_new_session=True)
  p.stdout.readline(); t = time.time(); os.killpg(p.pid, signal.SIGINT)
  try:
    _, err = p.communicate(timeout=30); print(name, "exit", p.returncode, f"{time.time()-t:.1f} s", "KeyboardInterrupt" in err)
  except subprocess.TimeoutExpired:
    print(name, "still running 30 s after SIGINT"); os.killpg(p.pid, signal.SIGKILL); p.communicate()
