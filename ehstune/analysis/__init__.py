"""Analysis stage: perturbation bounds, stability checks, the physical limit, sensitivity
and worst cases."""
