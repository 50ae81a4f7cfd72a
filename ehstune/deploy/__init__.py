"""Deployment stage: the gains file, code generation, native builds, the runtime and
verification."""
