"""Shared test setup: CPU, a persistent compilation cache, float32 matmuls at full precision."""
import os

os.environ.setdefault("JAX_PLATFORMS", "cpu")
os.environ.setdefault("JAX_COMPILATION_CACHE_DIR", os.path.expanduser("~/.cache/adaptive_q_jax"))

import jax  # noqa: E402

jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
