"""The learning-rate schedule: linear warm-up to the peak, then step decay (the paper: 3e-4 over
10k steps, halved every 20k)."""
from __future__ import annotations


def learning_rate(step: int, *, lr: float, warmup_steps: int, decay_every: int, decay_factor: float) -> float:
    """Learning rate of (0-based) ``step``."""
    if step < 0:
        raise ValueError(f"learning_rate: step must be >= 0, got {step!r}")
    warm = min(1.0, (step + 1) / warmup_steps) if warmup_steps > 0 else 1.0
    decays = max(0, step - warmup_steps) // decay_every if decay_every > 0 else 0
    return lr * warm * decay_factor**decays
