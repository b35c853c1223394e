"""Grounding diagnosis: where does a policy look, compared with what is relevant for the task?

``afp diagnose`` reads a policy's image-token attention through its adapter on ID and OOD frames, scores it
against relevance masks with Soft-IoU and EMD (mean and 95% CI per setting), and draws attention/mask
overlays on the camera images, ID and OOD side by side.
"""

from afp.errors import UserError


class DiagnoseError(UserError, ValueError):
    """A diagnosis request names something that is not there or is given twice; the message says which."""
