"""Refinement orchestration: crops, renders, the inner/outer loops and the public Refiner."""
