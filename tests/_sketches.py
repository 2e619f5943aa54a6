"""Sketches made like the paper's first experiment (the known-AU benchmark's protocol)."""

from torchface.synthetic import known_au_sketches

__all__ = ["known_au_sketches"]
