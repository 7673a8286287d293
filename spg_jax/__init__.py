"""spg-jax: a differentiable Smoothed Particle Galerkin (SPG) solver on JAX.

Importing the package enables JAX's 64-bit mode so that float64 runs are possible;
float32 runs pass float32 arrays explicitly (``precision="f32"``).
"""
import jax

jax.config.update("jax_enable_x64", True)

__version__ = "0.1.0"
