"""The mock recipe's research tools, not the trainer's core.

A tiny OASIS trained from scratch on the mock suite lacks what a pretrained VLM brings (which block a colour
names); these are what the recipe (``configs/train/oasis-tiny-mock.yaml``) adds for it and what measured it
(docs/training-log.md):

- :mod:`.pointing`: the pointing stage's samples, dense term, losses and held-out accuracy.
- :mod:`.stage`: the stage itself, plugged into :func:`oasis_server.train.trainer.train` as a
  :class:`~oasis_server.train.trainer.Stage` when a config asks for ``pointing_steps``.
- :mod:`.probe`: first-frame probes of a trained policy (``python -m oasis_server.train.mock_recipe.probe``).

``benchmarks/grounding.py`` (whether a from-scratch model learns the look-up at all) builds on :mod:`.pointing`.
"""
