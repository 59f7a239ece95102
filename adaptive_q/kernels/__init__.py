"""Hand-written device kernels (Pallas), each beside the plain JAX path it replaces."""
