"""The single-file OASIS checkpoint: one self-describing ``model.safetensors``, one idea a module.

- :mod:`~oasis_server.checkpoint.format`: save / load (strict, validated), the atomic write, ``LoadedCheckpoint``
- :mod:`~oasis_server.checkpoint.header`: the safetensors header parsed without reading tensors; file SHA-256
- :mod:`~oasis_server.checkpoint.metadata`: the ``oasis.*`` metadata fields, their codec and validation
- :mod:`~oasis_server.checkpoint.tensors`: empty (meta) builds, tied weights, strict tensor checks
- :mod:`~oasis_server.checkpoint.normalization`: quantile normalisation of state and actions
- :mod:`~oasis_server.checkpoint.random_init`: random-weight models and checkpoints (``oasis-ckpt init``)
- :mod:`~oasis_server.checkpoint.inspect`: a checkpoint described from its header (``oasis-ckpt inspect``)
- :mod:`~oasis_server.checkpoint.upstream`: import of upstream weights, key maps, LoRA merge (``oasis-ckpt import``)
- :mod:`~oasis_server.checkpoint.nominal_cameras`: nominal camera placements for checkpoints made without data
- :mod:`~oasis_server.checkpoint.errors`: :class:`CheckpointError`, the one exception for an unusable file

Import names from the module that holds them: this package re-exports nothing, so importing one module does
not import the others (normalisation needs numpy only, no torch).
"""
