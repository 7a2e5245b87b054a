"""PyTorch references the JAX models are tested against (written from the original papers' code, not copied)."""
