"""Plumbing the training scripts share, written once: none of it is the method.

As CleanRL keeps `cleanrl_utils/` beside its one-file scripts, this package holds what the scripts import
rather than carry: argument checks (`checks`), VLM weights (`weights`: download, checkpoint reading, OpenAI
layout -> open_clip), positives files (`positives`), run records and console output (`records`), and
checkpoints, resume and preemption (`resume`). The environment, image pipeline, VLM encode, reward heads,
ranking losses, buffers, SAC and the training loop stay in each script.
"""
PROJECT_VERSION = "0.2.0"
