"""Training back ends (thesis ch. 4 and 5): learned place descriptors and scene descriptors.

Everything here that needs PyTorch imports it lazily, through :func:`torch_support.require_torch`, so
the server starts, lists these job kinds and runs every other feature without the optional extra
``odoviz-server[train]`` (docs/training.md).
"""

from __future__ import annotations

#: The optional extra (pyproject ``[project.optional-dependencies]``) the training code needs.
TRAIN_EXTRA = "train"
