"""The intermediate model space: landmark-guided non-rigid registration, deformation transfer
of blendshapes onto a new face, and the barycentric map back onto the target's own mesh."""
