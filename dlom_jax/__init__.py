"""dlom_jax: shape control of deformable linear objects with JAX and MuJoCo MJX."""

__version__ = "0.1.0"
