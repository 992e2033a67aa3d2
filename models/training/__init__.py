"""Training of the project's own depth and flow networks (the ``torch`` extra; CPU is enough).

The recipes follow the paper's training framework (DF-VO §IV): self-supervised photometric losses
with edge-aware smoothness and cross-view consistency, plus supervision the project generates itself
(stereo block matching, rendered scenes with exact depth and flow, sensor depth).
"""
