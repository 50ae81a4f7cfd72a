"""Identification of the plant from rig logs (SPEC §12): logs → estimates with intervals →
an identified study, and the excitation experiments that make good logs."""
