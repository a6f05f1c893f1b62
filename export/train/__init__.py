"""Training of Sparse4Dv3 (spec sparse4dv3_training.md): data, sampler, trainer, CLI (`sparse4d-train`).

Matching, losses and temporal denoising live in `targets`, `losses` and `denoising`.
"""
