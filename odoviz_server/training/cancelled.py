"""The one cancellation error of every training job (descriptor, embed, VAE, scene classifier).

The training cores sit below the job framework (docs/architecture.md), so they raise this typed
error and the training plugin turns it into the framework's ``JobCancelled``. The last finished
epoch's checkpoint stays, to resume from.
"""

from __future__ import annotations

from odoviz_server.errors import OdovizError


class TrainingCancelled(OdovizError):
    """The user cancelled a training or embedding job."""
