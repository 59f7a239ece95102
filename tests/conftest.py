"""Shared test setup: the CPU backend and a persistent compilation cache, for this process and
the `python -m experiments...` subprocesses the tests start (they inherit these variables).

The cache is ~/.cache/adaptive_q_jax unless JAX_COMPILATION_CACHE_DIR names another folder
(.ci/run gives it an empty one). It keeps every compiled program, however fast it compiled: each
subprocess would otherwise recompile the same few dozen small programs (about 2 s a process).
"""
import os

os.environ.setdefault("JAX_PLATFORMS", "cpu")
os.environ.setdefault("JAX_COMPILATION_CACHE_DIR", os.path.expanduser("~/.cache/adaptive_q_jax"))
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0")
